"""Latency of the planner step (features + gated model + candidate simulation and scoring), ``make bench``.

Scenes: :func:`nuplan_te_planner.scenarios.traffic_scene` with 10, 20 and 40 agents (vehicles, pedestrians, cyclists on
a three-lane road with an oncoming lane), the ego at 10 m/s. The model has random weights (``torch.manual_seed(0)``)
unless ``--checkpoint`` is given; latency does not depend on the weights except through who the gate freezes.
Prints the median and 90th percentile of each stage over ``--runs`` steps after ``--warmup`` steps.

Then the model stage on Synth14 scenes (seed 0, log step 50 of each type, or ``--types``), with the model's padding
trim (the default) and without, alternated step by step: ``traffic_scene`` fills every input slot, Synth14 frames
hold 2-26 lanes and 0-11 agents of the 40 and 20 the inputs are padded to.
"""

from __future__ import annotations

import argparse
import logging
import statistics
from typing import Dict, List

import torch

from nuplan_te_planner.model import GameFormer
from nuplan_te_planner.planner import PlannerConfig, TEPlanner
from nuplan_te_planner.scenarios import traffic_scene

STAGES = ("features", "model", "scoring", "total")


def _p90(samples: List[float]) -> float:
    ordered = sorted(samples)
    return ordered[min(len(ordered) - 1, int(round(0.9 * (len(ordered) - 1))))]


def bench(agents: int, planner: TEPlanner, warmup: int, runs: int) -> Dict[str, List[float]]:
    scene = traffic_scene(agents, seed=agents)
    for _ in range(warmup):
        planner.plan(scene)
    samples: Dict[str, List[float]] = {stage: [] for stage in STAGES}
    candidates = 0
    for _ in range(runs):
        report = planner.plan(scene).report
        candidates = len(report.candidate_sources)
        for stage in STAGES:
            samples[stage].append(report.timings_ms[stage])
    samples["candidates"] = [float(candidates)]
    return samples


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
    parser.add_argument("--agents", type=int, nargs="+", default=[10, 20, 40])
    parser.add_argument("--runs", type=int, default=30)
    parser.add_argument("--warmup", type=int, default=5)
    parser.add_argument("--threads", type=int, default=2)
    parser.add_argument("--checkpoint", default=None)
    parser.add_argument("--synth14-runs", type=int, default=5, help="steps per Synth14 scene and trim setting")
    parser.add_argument("--types", nargs="+", default=None, help="Synth14 types (default: all 14)")
    args = parser.parse_args(argv)
    logging.getLogger("nuplan_te_planner").setLevel(logging.ERROR)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    config = PlannerConfig()
    planner = (
        TEPlanner(checkpoint_path=args.checkpoint, config=config)
        if args.checkpoint
        else TEPlanner(GameFormer().eval(), config=config)
    )
    print(
        f"planner step, gate {config.thresholds}, sources {config.candidate_sources}, "
        f"forecasts {config.forecast_mode}, torch threads {args.threads}, {args.runs} runs"
    )
    header = f"{'agents':>6} {'cands':>5} " + " ".join(f"{s + ' p50':>13} {s + ' p90':>13}" for s in STAGES)
    print(header)
    for agents in args.agents:
        samples = bench(agents, planner, args.warmup, args.runs)
        cells = " ".join(f"{statistics.median(samples[s]):11.1f}ms {_p90(samples[s]):11.1f}ms" for s in STAGES)
        print(f"{agents:>6} {int(samples['candidates'][0]):>5} {cells}")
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
