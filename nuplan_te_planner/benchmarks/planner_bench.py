"""Latency of the planner step (features + gated model + candidate simulation and scoring), ``make bench``.

Scenes: :func:`nuplan_te_planner.scenarios.traffic_scene` with 10, 20 and 40 agents (vehicles, pedestrians, cyclists on
a three-lane road with an oncoming lane), the ego at 10 m/s, and the dense city grid
(:func:`nuplan_te_planner.scenarios.city_grid.city_grid_scene`). The planner is the one users run: the shipped
checkpoint with its options (``--preset synth14``: its calibrated gate, hedged forecasts, the plan head and centre
lines as candidates, PDM-Hybrid). ``--preset none`` runs ``PlannerConfig()``'s defaults (the paper's thresholds, all
three candidate sources); ``--checkpoint PATH`` another state dict, ``--checkpoint random`` random weights
(``torch.manual_seed(0)``): latency depends on the weights only through who the gate freezes.
Prints the median and 90th percentile of each stage over ``--runs`` steps after ``--warmup`` steps.

Then the step beside other threads (``--thread-runs`` steps per row; skipped with 0): ``traffic_scene(20)``, 1 torch
thread, the step alone, two planners in two threads, and one planner beside a thread that computes in Python (what
nuPlan's own simulation does in the thread next to a planner under ``single_machine_thread_pool``), each in-process
and in a step process of its own (:mod:`nuplan_te_planner.step_process`), with each row's ratio to the step alone.

Then the forward in bfloat16 autocast (``PlannerConfig(precision="bf16")``) against float32, the two planners
alternated step by step on the same scenes (``--precision-runs`` rounds; 0 skips it): model stage and whole step
medians, their ratios, and how far the bf16 planner's plan-head candidate lies from float32's.

Then the step with the lane-change proposals against the step without, alternated the same way
(``--lane-change-runs`` rounds; 0 skips it): the medians and ratios, the candidates scored and the share of steps
that picked a lane change.

``--data PATH ...`` adds four frames, spread evenly over the first scenario, of each recorded log to the scenes, and
the synth14 preset becomes the recorded-log preset (its gate calibrated on recorded frames). ``--lane-changes`` turns
on the lane-change proposals (``ProposalConfig.lane_changes``: up to ten more candidates where a route lane lies beside
the ego's; off in the presets).

Then the model stage on Synth14 scenes (seed 0, log step 50 of each type, or ``--types``), with the model's padding
trim (the default) and without, alternated step by step: ``traffic_scene`` fills every input slot, Synth14 frames
hold 2-26 lanes and 0-11 agents of the 40 and 20 the inputs are padded to.
"""

from __future__ import annotations

import argparse
import copy
import logging
import statistics
import threading
import time
from dataclasses import replace
from typing import Callable, Dict, List

import numpy as np
import torch

from nuplan_te_planner.model import GameFormer
from nuplan_te_planner.model.checkpoint import RANDOM_WEIGHTS
from nuplan_te_planner.planner import (
    LANE_CHANGE_SOURCE,
    PLAN_STAGES,
    SHIPPED_CHECKPOINT_OPTIONS,
    SHIPPED_CHECKPOINT_REALLOG_OPTIONS,
    PlannerConfig,
    TEPlanner,
)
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


def recorded_log_scenes(paths: List[str], frames: int = 4) -> Dict[str, Scene]:
    """``frames`` scenes spread evenly over the first scenario of each recorded log under ``paths`` (files or
    folders; :mod:`nuplan_te_planner.reallogs`), named by file and log step."""
    from nuplan_te_planner.reallogs import find_log_files, log_scenarios
    from nuplan_te_planner.reallogs.scenarios import file_stem

    scenes: Dict[str, Scene] = {}
    for path in find_log_files(paths):
        scenarios, _ = log_scenarios(path)
        if not scenarios:
            continue
        scenario = scenarios[0]
        every = max(scenario.duration_steps // frames, 1)
        for step in range(scenario.start_step, scenario.start_step + scenario.duration_steps, every)[:frames]:
            scenes[f"{file_stem(path)} @{step}"] = scenario.scene(step)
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


def _name_width(samples: Dict[str, object]) -> int:
    """The scene column's width: 22, or the longest scene name (recorded-log frames are named by file)."""
    return max([22] + [len(name) for name in samples])


def format_tables(samples: Dict[str, Dict[str, List[float]]], device: str) -> str:
    """The stage table and the metric-group table (medians [ms]; the step's p90 too)."""
    median = statistics.median
    w = _name_width(samples)
    lines = [
        f"{'scene (agents/lanes)':>{w}} {'device':>6} {'cands':>5} "
        + " ".join(f"{s:>10}" for s in STAGE_COLUMNS)
        + f" {'total p90':>10}"
    ]
    for name, row in samples.items():
        cells = " ".join(f"{median(row[s]):10.1f}" for s in STAGE_COLUMNS)
        lines.append(f"{name:>{w}} {device:>6} {int(row['candidates_count'][0]):>5} {cells} {_p90(row['total']):10.1f}")
    groups = [g.split(".", 1)[1] for g in METRIC_GROUPS]
    lines += ["", f"{'metric groups, ms':>{w}} " + " ".join(f"{g:>10}" for g in groups)]
    for name, row in samples.items():
        lines.append(f"{name:>{w}} " + " ".join(f"{median(row[g]):10.1f}" for g in METRIC_GROUPS))
    dense = [n for n in samples if n.startswith("city grid")]
    if dense and "traffic 20" in samples:
        ratio = median(samples[dense[0]]["total"]) / median(samples["traffic 20"]["total"])
        lines.append(f"\n{dense[0]} / traffic 20 step median: {ratio:.2f}")
    return "\n".join(lines)


def python_busy_loop(stop: threading.Event) -> None:
    """Python work until ``stop``: small numpy operations and plain Python (neither lets go of the GIL), as a
    simulation's bookkeeping in the thread next to a planner does."""
    pose = np.zeros(3)
    while not stop.is_set():
        for _ in range(50):
            pose = np.add(pose, 1e-3)
        sum(k * k for k in range(100))


def _steps_ms(step: Callable[[], object], runs: int) -> List[float]:
    samples = []
    for _ in range(runs):
        start = time.perf_counter()
        step()
        samples.append((time.perf_counter() - start) * 1000.0)
    return samples


def bench_threads(make_step: Callable[[], Callable[[], object]], runs: int) -> Dict[str, List[float]]:
    """Step wall times [ms] of ``make_step()``'s step: alone, two planners in two threads (both threads' steps),
    and beside :func:`python_busy_loop` in another thread."""
    step = make_step()
    other = make_step()
    step()
    other()  # warm-up
    samples = {"alone": _steps_ms(step, runs)}
    pair: List[float] = []

    def run_other() -> None:
        pair.extend(_steps_ms(other, runs))

    thread = threading.Thread(target=run_other)
    thread.start()
    pair.extend(_steps_ms(step, runs))
    thread.join()
    samples["two planners, two threads"] = pair
    stop = threading.Event()
    busy = threading.Thread(target=python_busy_loop, args=(stop,))
    busy.start()
    try:
        samples["beside a Python-busy thread"] = _steps_ms(step, runs)
    finally:
        stop.set()
        busy.join()
    return samples


def format_threads(rows: Dict[str, Dict[str, List[float]]]) -> str:
    """Per arrangement, each placement's step median [ms] and its ratio to the same placement alone."""
    placements = list(rows)
    arrangements = list(next(iter(rows.values())))
    lines = [f"{'step beside other threads':>28} " + " ".join(f"{p:>24}" for p in placements)]
    for arrangement in arrangements:
        cells = []
        for placement in placements:
            median = statistics.median(rows[placement][arrangement])
            alone = statistics.median(rows[placement]["alone"])
            cells.append(f"{median:9.1f} ms ({median / alone:5.2f}x)")
        lines.append(f"{arrangement:>28} " + " ".join(f"{c:>24}" for c in cells))
    return "\n".join(lines)


def thread_rows(checkpoint, config: PlannerConfig, runs: int) -> Dict[str, Dict[str, List[float]]]:
    """:func:`bench_threads` with the step in-process and in a step process, on ``traffic_scene(20)``."""
    from nuplan_te_planner.model.checkpoint import resolve_checkpoint
    from nuplan_te_planner.step_process import PlannerSpec, StepProcess

    scene = traffic_scene(20)
    path = None if checkpoint == RANDOM_WEIGHTS else resolve_checkpoint(checkpoint)
    spec = PlannerSpec(path, config, seed=0, torch_threads=1)
    threads_before = torch.get_num_threads()
    torch.set_num_threads(1)
    children: List[StepProcess] = []

    def in_process() -> Callable[[], object]:
        planner = spec.build()
        return lambda: planner.plan(scene)

    def in_step_process() -> Callable[[], object]:
        children.append(StepProcess(spec))
        return lambda child=children[-1]: child.plan(scene)

    try:
        return {"in-process": bench_threads(in_process, runs), "step process": bench_threads(in_step_process, runs)}
    finally:
        for child in children:
            child.close()
        torch.set_num_threads(threads_before)


def bench_alternated(
    scenes: Dict[str, Scene], planners: Dict[str, TEPlanner], runs: int
) -> Dict[str, Dict[str, Dict[str, List[float]]]]:
    """Per scene, per planner variant: the model stage's and the step's milliseconds of ``runs`` steps, the planners
    alternated step by step (the same load on the machine for each), how many candidates each step scored, whether
    it picked a lane change, and (``plan_gap_m``) the largest distance [m] of each step's plan-head candidate from
    the first planner's."""
    samples = {
        name: {v: {"model": [], "total": [], "candidates": [], "lane_change": [], "plan_gap_m": []} for v in planners}
        for name in scenes
    }
    for name, scene in scenes.items():
        for planner in planners.values():
            planner.plan(scene)  # warm-up
        for _ in range(runs):
            plans = {}
            for variant, planner in planners.items():
                report = planner.plan(scene).report
                row = samples[name][variant]
                row["model"].append(report.timings_ms["model"])
                row["total"].append(report.timings_ms["total"])
                sources = report.candidate_sources
                row["candidates"].append(float(len(sources)))
                picked = sources[report.chosen] if 0 <= report.chosen < len(sources) else None
                row["lane_change"].append(float(picked == LANE_CHANGE_SOURCE))
                plans[variant] = (
                    report.candidate_poses[sources.index("planner_plan")] if "planner_plan" in sources else None
                )
            first = next(iter(plans.values()))
            for variant, plan in plans.items():
                gap = np.nan if plan is None or first is None else float(np.abs(plan[:, :2] - first[:, :2]).max())
                samples[name][variant]["plan_gap_m"].append(gap)
    return samples


def format_alternated(samples: Dict[str, Dict[str, Dict[str, List[float]]]], title: str) -> str:
    """Model and step medians [ms] per variant (column ``title``), each variant's ratio to the first, the median
    number of candidates, the share of steps that picked a lane change, and the plan gap."""
    median = statistics.median
    variants = list(next(iter(samples.values())))
    base = variants[0]
    w = _name_width(samples)
    lines = [
        f"{'scene (agents/lanes)':>{w}} {title:>12} {'model':>8} {'step':>8} {'model x':>8} {'step x':>8} "
        f"{'candidates':>10} {'lane chg':>8} {'plan gap m':>10}"
    ]
    for name, rows in samples.items():
        for variant in variants:
            row = rows[variant]
            model, step = median(row["model"]), median(row["total"])
            model_x = model / median(rows[base]["model"])
            step_x = step / median(rows[base]["total"])
            gap = max(row["plan_gap_m"])
            lines.append(
                f"{name:>{w}} {variant:>12} {model:8.1f} {step:8.1f} {model_x:8.2f} {step_x:8.2f} "
                f"{median(row['candidates']):10.0f} {statistics.mean(row['lane_change']):8.2f} {gap:10.3f}"
            )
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
    parser.add_argument(
        "--thread-runs", type=int, default=5, help="steps per row of the table beside other threads (0: skip it)"
    )
    parser.add_argument(
        "--precision-runs", type=int, default=5, help="rounds of the bf16-against-float32 table (0: skip it)"
    )
    parser.add_argument(
        "--data",
        nargs="+",
        default=None,
        metavar="PATH",
        help="recorded logs (ScenarioNet / CommonRoad files or folders): four frames of each file's first scenario "
        "join the scenes, with the recorded-log preset's gate",
    )
    parser.add_argument(
        "--lane-change-runs",
        type=int,
        default=5,
        help="rounds of the table of the step with lane-change proposals against without (0: skip it)",
    )
    parser.add_argument(
        "--lane-changes",
        action="store_true",
        help="the centre-line proposals change into route lanes beside the ego's (ProposalConfig.lane_changes)",
    )
    args = parser.parse_args(argv)
    logging.getLogger("nuplan_te_planner").setLevel(logging.ERROR)
    torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    if args.preset == "synth14":
        options = SHIPPED_CHECKPOINT_REALLOG_OPTIONS if args.data else SHIPPED_CHECKPOINT_OPTIONS
        config = PlannerConfig(**options)
    else:
        config = PlannerConfig()
    if args.lane_changes:
        config = replace(config, proposals=replace(config.proposals, lane_changes=True))
    planner = (
        TEPlanner(GameFormer().eval(), config=config)
        if args.checkpoint == RANDOM_WEIGHTS
        else TEPlanner(checkpoint_path=args.checkpoint, config=config)
    )
    weights = "random weights" if args.checkpoint == RANDOM_WEIGHTS else args.checkpoint or "the shipped checkpoint"
    print(
        f"planner step, {weights}, preset {args.preset}: gate {config.thresholds}, sources "
        f"{config.candidate_sources}, forecasts {config.forecast_mode}, hybrid {config.hybrid_horizon_s}, "
        f"lane changes {config.proposals.lane_changes}, torch threads {args.threads}, {args.runs} rounds\n"
    )
    scenes = bench_scenes()
    if args.data:
        scenes.update(recorded_log_scenes(args.data))
    print(format_tables(bench(scenes, planner, args.warmup, args.runs), "cpu"))
    if torch.cuda.is_available():  # the same weights on the GPU (the scorer stays on the CPU)
        on_gpu = TEPlanner(copy.deepcopy(planner.model), config=replace(config, device="cuda"))
        print(f"\nCUDA ({torch.cuda.get_device_name(0)}):\n")
        print(format_tables(bench(scenes, on_gpu, args.warmup, args.runs), "cuda"))
    if args.thread_runs > 0:
        print(f"\ntraffic 20, 1 torch thread, {args.thread_runs} steps per row:\n")
        print(format_threads(thread_rows(args.checkpoint, config, args.thread_runs)))
    if args.precision_runs > 0:
        from nuplan_te_planner.model.precision import has_native_bf16

        planners = {p: TEPlanner(planner.model, config=replace(config, precision=p)) for p in ("32", "bf16")}
        native = "native" if has_native_bf16(torch.device("cpu")) else "emulated (no AVX512-BF16 / AMX)"
        print(f"\nbfloat16 autocast against float32, cpu bf16 {native}, {args.precision_runs} alternated rounds:\n")
        print(format_alternated(bench_alternated(scenes, planners, args.precision_runs), "precision"))
    if args.lane_change_runs > 0:
        proposals = config.proposals
        planners = {
            ("on" if on else "off"): TEPlanner(
                planner.model, config=replace(config, proposals=replace(proposals, lane_changes=on))
            )
            for on in (proposals.lane_changes, not proposals.lane_changes)
        }
        print(f"\nlane-change proposals (ProposalConfig.lane_changes), {args.lane_change_runs} alternated rounds:\n")
        print(format_alternated(bench_alternated(scenes, planners, args.lane_change_runs), "lane changes"))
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
