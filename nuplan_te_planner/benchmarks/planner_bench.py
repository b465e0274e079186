"""Latency of the planner step (features + gated model + candidate simulation and scoring), ``make bench``.

Scenes: :func:`nuplan_te_planner.scenarios.traffic_scene` with 10, 20 and 40 agents (vehicles, pedestrians, cyclists on
a three-lane road with an oncoming lane), the ego at 10 m/s, and the dense city grid
(:func:`nuplan_te_planner.scenarios.city_grid.city_grid_scene`). The planner is the one users run: the shipped
checkpoint with its options (``--preset synth14``: its calibrated gate, hedged forecasts, the plan head and centre
lines as candidates, PDM-Hybrid). ``--preset none`` runs ``PlannerConfig()``'s defaults (the paper's thresholds, all
three candidate sources); ``--checkpoint PATH`` another state dict, ``--checkpoint random`` random weights
(``torch.manual_seed(0)``): latency depends on the weights only through who the gate freezes.
Prints the median and 90th percentile of each stage over ``--runs`` steps after ``--warmup`` steps.

Then the model stage on Synth14 scenes (seed 0, log step 50 of each type, or ``--types``), with the model's padding
trim (the default) and without, alternated step by step: ``traffic_scene`` fills every input slot, Synth14 frames
hold 2-26 lanes and 0-11 agents of the 40 and 20 the inputs are padded to.
"""

from __future__ import annotations

import argparse
import copy
import logging
import statistics
from dataclasses import replace
from typing import Dict, List

import torch

from nuplan_te_planner.model import GameFormer
from nuplan_te_planner.model.checkpoint import RANDOM_WEIGHTS
from nuplan_te_planner.planner import PLAN_STAGES, SHIPPED_CHECKPOINT_OPTIONS, PlannerConfig, TEPlanner
from nuplan_te_planner.scenarios import traffic_scene
from nuplan_te_planner.scenarios.city_grid import city_grid_scene
from nuplan_te_planner.scene import Scene
from nuplan_te_planner.scoring import METRIC_GROUPS

#: The stage columns of the first table (the metric groups go to the second).
STAGE_COLUMNS = ("features", "model", "forecasts", "map", "candidates", "rollouts", "metrics", "total")


def _p90(samples: List[float]) -> float:
    ordered = sorted(samples)
    return ordered[min(len(ordered) - 1, int(round(0.9 * (len(ordered) - 1))))]


def bench_scenes() -> Dict[str, Scene]:
    """The benchmark's scenes by row name."""
    scenes = {f"traffic {n}": traffic_scene(n, seed=n) for n in (10, 20, 40)}
    dense = city_grid_scene()
    scenes[f"city grid {len(dense.agents)}/{len(dense.map.lanes)}"] = dense
    return scenes


def bench(scenes: Dict[str, Scene], planner: TEPlanner, warmup: int, runs: int) -> Dict[str, Dict[str, List[float]]]:
    """Per scene and stage of :data:`PLAN_STAGES`, the milliseconds of ``runs`` steps (scenes round-robin)."""
    for _ in range(warmup):
        for scene in scenes.values():
            planner.plan(scene)
    samples: Dict[str, Dict[str, List[float]]] = {name: {stage: [] for stage in PLAN_STAGES} for name in scenes}
    for _ in range(runs):
        for name, scene in scenes.items():
            report = planner.plan(scene).report
            for stage in PLAN_STAGES:
                samples[name][stage].append(report.timings_ms.get(stage, 0.0))
            samples[name]["candidates_count"] = [float(len(report.candidate_sources))]
    return samples


def format_tables(samples: Dict[str, Dict[str, List[float]]], device: str) -> str:
    """The stage table and the metric-group table (medians [ms]; the step's p90 too)."""
    median = statistics.median
    lines = [
        f"{'scene (agents/lanes)':>22} {'device':>6} {'cands':>5} "
        + " ".join(f"{s:>10}" for s in STAGE_COLUMNS)
        + f" {'total p90':>10}"
    ]
    for name, row in samples.items():
        cells = " ".join(f"{median(row[s]):10.1f}" for s in STAGE_COLUMNS)
        lines.append(f"{name:>22} {device:>6} {int(row['candidates_count'][0]):>5} {cells} {_p90(row['total']):10.1f}")
    groups = [g.split(".", 1)[1] for g in METRIC_GROUPS]
    lines += ["", f"{'metric groups, ms':>22} " + " ".join(f"{g:>10}" for g in groups)]
    for name, row in samples.items():
        lines.append(f"{name:>22} " + " ".join(f"{median(row[g]):10.1f}" for g in METRIC_GROUPS))
    dense = [n for n in samples if n.startswith("city grid")]
    if dense and "traffic 20" in samples:
        ratio = median(samples[dense[0]]["total"]) / median(samples["traffic 20"]["total"])
        lines.append(f"\n{dense[0]} / traffic 20 step median: {ratio:.2f}")
    return "\n".join(lines)


def bench_trim(planner: TEPlanner, types: List[str], runs: int) -> Dict[bool, List[float]]:
    """Model-stage milliseconds of each Synth14 scene, trim on and off alternated (same outputs either way)."""
    from nuplan_te_planner.scenarios.families import generate

    scenes = [generate(name, 0).scene(50) for name in types]
    samples: Dict[bool, List[float]] = {True: [], False: []}
    for scene in scenes:
        planner.plan(scene)  # warm-up
        for _ in range(runs):
            for trim in (True, False):
                planner.model.trim_padding = trim
                samples[trim].append(planner.plan(scene).report.timings_ms["model"])
    planner.model.trim_padding = True
    return samples


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument(
        "--checkpoint", default=None, help=f"a state dict, or {RANDOM_WEIGHTS!r} (default: the shipped checkpoint)"
    )
    parser.add_argument(
        "--preset",
        default="synth14",
        choices=["synth14", "none"],
        help="synth14: the shipped checkpoint's options; none: PlannerConfig's defaults",
    )
    parser.add_argument("--synth14-runs", type=int, default=5, help="steps per Synth14 scene and trim setting")
    parser.add_argument("--types", nargs="+", default=None, help="Synth14 types (default: all 14)")
    args = parser.parse_args(argv)
    logging.getLogger("nuplan_te_planner").setLevel(logging.ERROR)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    config = PlannerConfig(**SHIPPED_CHECKPOINT_OPTIONS) if args.preset == "synth14" else PlannerConfig()
    planner = (
        TEPlanner(GameFormer().eval(), config=config)
        if args.checkpoint == RANDOM_WEIGHTS
        else TEPlanner(checkpoint_path=args.checkpoint, config=config)
    )
    weights = "random weights" if args.checkpoint == RANDOM_WEIGHTS else args.checkpoint or "the shipped checkpoint"
    print(
        f"planner step, {weights}, preset {args.preset}: gate {config.thresholds}, sources "
        f"{config.candidate_sources}, forecasts {config.forecast_mode}, hybrid {config.hybrid_horizon_s}, "
        f"torch threads {args.threads}, {args.runs} rounds\n"
    )
    scenes = bench_scenes()
    print(format_tables(bench(scenes, planner, args.warmup, args.runs), "cpu"))
    if torch.cuda.is_available():  # the same weights on the GPU (the scorer stays on the CPU)
        on_gpu = TEPlanner(copy.deepcopy(planner.model), config=replace(config, device="cuda"))
        print(f"\nCUDA ({torch.cuda.get_device_name(0)}):\n")
        print(format_tables(bench(scenes, on_gpu, args.warmup, args.runs), "cuda"))
    from nuplan_te_planner.scenarios.families import FAMILIES

    types = args.types or sorted(FAMILIES)
    trim = bench_trim(planner, types, args.synth14_runs)
    on, off = statistics.median(trim[True]), statistics.median(trim[False])
    print(
        f"\nSynth14 model stage ({len(types)} scenes x {args.synth14_runs} steps): trimmed p50 {on:.1f} ms "
        f"p90 {_p90(trim[True]):.1f} ms, padded p50 {off:.1f} ms p90 {_p90(trim[False]):.1f} ms, "
        f"trimmed / padded {on / off:.2f}"
    )


if __name__ == "__main__":
    main()
