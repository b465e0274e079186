"""Run a planner over a scenario suite in several challenges, in parallel, and write nuPlan-style results.

Outputs under ``out``: ``leaderboard.csv`` / ``leaderboard.md`` (OLS, NR-CLS, R-CLS per scenario type and overall, x100
as in the paper's tables), ``metrics_<challenge>.csv`` (one row per scenario: every metric and the score) and
``runtime.csv`` (planner step time statistics per challenge).
"""

from __future__ import annotations

import csv
import logging
import os
import statistics
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, replace
from typing import Dict, Iterable, List, Optional, Sequence, Tuple

from tqdm import tqdm

from nuplan_te_planner.model.checkpoint import RANDOM_WEIGHTS, resolve_checkpoint
from nuplan_te_planner.runner.metrics import ScenarioResult, aggregate, evaluate
from nuplan_te_planner.runner.planners import PLANNERS, ExpertReplay, IDMFollower, RunnerPlanner, TEPlannerAdapter
from nuplan_te_planner.runner.simulation import CHALLENGES, run
from nuplan_te_planner.scenarios.families import FAMILIES, generate

logger = logging.getLogger(__name__)

CHALLENGE_COLUMNS = {
    "open_loop_boxes": "OLS",
    "closed_loop_nonreactive_agents": "NR-CLS",
    "closed_loop_reactive_agents": "R-CLS",
}


@dataclass(frozen=True)
class PlannerSpec:
    """How a worker builds its planner (picklable)."""

    name: str
    checkpoint: Optional[str] = None
    thresholds: Optional[Tuple[float, ...]] = (30.0, 28.0)
    forecast_mode: str = "most_likely"
    hybrid_horizon_s: Optional[float] = None
    candidate_sources: Optional[Tuple[str, ...]] = None  # None: PlannerConfig's default (all sources)
    device: str = "cpu"  # the model's torch device (each worker process opens its own CUDA context)
    precision: str = "32"  # the forward's arithmetic: 32, bf16, auto (PlannerConfig.precision)
    progress_on_route_only: bool = False  # ScorerConfig.progress_on_route_only
    lane_changes: bool = False  # ProposalConfig.lane_changes

    def planner_config(self):
        """The TE planner's :class:`~nuplan_te_planner.planner.PlannerConfig` (validated on construction)."""
        from dataclasses import replace

        from nuplan_te_planner.planner import PLANNER_SCORER, PlannerConfig
        from nuplan_te_planner.scoring.proposals import ProposalConfig

        sources = {} if self.candidate_sources is None else {"candidate_sources": tuple(self.candidate_sources)}
        return PlannerConfig(
            thresholds=self.thresholds,
            forecast_mode=self.forecast_mode,
            hybrid_horizon_s=self.hybrid_horizon_s,
            device=self.device,
            precision=self.precision,
            scorer=replace(PLANNER_SCORER, progress_on_route_only=self.progress_on_route_only),
            proposals=ProposalConfig(lane_changes=self.lane_changes),
            **sources,
        )

    def build(self) -> RunnerPlanner:
        if self.name == "expert_replay":
            return ExpertReplay()
        if self.name == "idm_follower":
            return IDMFollower()
        if self.name == "te_planner":
            return TEPlannerAdapter.build(self.checkpoint, self.planner_config())
        raise ValueError(f"unknown planner {self.name!r}; known: {PLANNERS}")


_WORKER_PLANNER: Optional[RunnerPlanner] = None


def _init_worker(spec: PlannerSpec, threads: int) -> None:
    global _WORKER_PLANNER
    import torch

    torch.set_num_threads(threads)
    logging.getLogger("nuplan_te_planner").setLevel(logging.ERROR)
    _WORKER_PLANNER = spec.build()


def _task(job: Tuple) -> ScenarioResult:
    """A Synth14 job ``(type, seed, challenge)`` or a recorded-log job ``("reallog", file, index, challenge)``."""
    if job[0] == REALLOG_JOB:
        from nuplan_te_planner.reallogs import log_scenarios

        _, path, index, challenge, window = job
        scenario = log_scenarios(path, window)[0][index]
    else:
        scenario_type, seed, challenge = job
        scenario = generate(scenario_type, seed)
    return evaluate(run(scenario, _WORKER_PLANNER, challenge))


REALLOG_JOB = "reallog"


def run_suite(
    spec: PlannerSpec,
    challenges: Sequence[str] = CHALLENGES,
    scenarios_per_type: int = 1,
    seed: int = 0,
    types: Optional[Iterable[str]] = None,
    workers: int = 2,
    progress: bool = True,
    reallog_scenarios: Optional[Sequence[Tuple[str, int, str]]] = None,
    reallog_window=None,
    seeds: Optional[Sequence[int]] = None,
) -> List[ScenarioResult]:
    """Every (scenario, challenge) pair; ``workers`` processes (1 runs in this process).

    Synth14: ``scenarios_per_type`` seeds per type from ``seed`` on, or the listed ``seeds`` (one scenario per type
    and seed).

    ``reallog_scenarios``: ``(file, index, token)`` of recorded-log scenarios (:func:`nuplan_te_planner.reallogs.
    load_suite`, cut with ``reallog_window``, a :class:`~nuplan_te_planner.reallogs.WindowConfig`) to run instead of
    Synth14's (then ``scenarios_per_type``, ``seed`` and ``types`` are not used)."""
    if spec.name not in PLANNERS:
        raise ValueError(f"unknown planner {spec.name!r}; known: {PLANNERS}")
    if spec.name == "te_planner":  # a bad option or checkpoint fails here, not in every worker
        spec.planner_config()
        spec = replace(spec, checkpoint=resolve_checkpoint(spec.checkpoint) or RANDOM_WEIGHTS)
        if spec.checkpoint != RANDOM_WEIGHTS and not os.path.isfile(spec.checkpoint):
            raise FileNotFoundError(f"checkpoint {spec.checkpoint!r} does not exist (see checkpoints/README.md)")
    for challenge in challenges:
        if challenge not in CHALLENGES:
            raise ValueError(f"unknown challenge {challenge!r}; known: {CHALLENGES}")
    if reallog_scenarios is not None:
        jobs: List[Tuple] = [
            (REALLOG_JOB, path, index, challenge, reallog_window)
            for challenge in challenges
            for path, index, _ in reallog_scenarios
        ]
    else:
        names = sorted(FAMILIES) if types is None else list(types)
        unknown = set(names) - set(FAMILIES)
        if unknown:
            raise KeyError(f"unknown scenario types {sorted(unknown)}; known: {sorted(FAMILIES)}")
        chosen = list(seeds) if seeds is not None else [seed + k for k in range(scenarios_per_type)]
        jobs = [(name, s, challenge) for challenge in challenges for name in names for s in chosen]
    bar = tqdm(total=len(jobs), desc=f"{spec.name}", unit="run", disable=not progress)
    results: List[ScenarioResult] = []
    threads = max(1, (os.cpu_count() or 1) // max(workers, 1))
    if workers <= 1:
        import torch

        package_logger = logging.getLogger("nuplan_te_planner")
        previous = package_logger.level, torch.get_num_threads()
        try:  # the worker settings, in this process for the run only
            _init_worker(spec, threads)
            for job in jobs:
                results.append(_task(job))
                bar.update()
        finally:
            package_logger.setLevel(previous[0])
            torch.set_num_threads(previous[1])
    else:
        with ProcessPoolExecutor(workers, initializer=_init_worker, initargs=(spec, threads)) as pool:
            for result in pool.map(_task, jobs):
                results.append(result)
                bar.update()
    bar.close()
    return results


def log_file_of(token: str) -> str:
    """The ``<source>/<file stem>`` part of a recorded-log scenario token (``<source>/<file>/<ego>/<start>``)."""
    return "/".join(token.split("/")[:2])


def leaderboard(results: Sequence[ScenarioResult], group_by_file: bool = False) -> Tuple[List[str], List[List[str]]]:
    """Rows: every scenario type (or, ``group_by_file``, every recorded log file) and ``all``; columns: the
    challenges' scores x100 (nuPlan's aggregation)."""
    if group_by_file:
        results = [replace(r, scenario_type=log_file_of(r.token)) for r in results]
    challenges = [c for c in CHALLENGES if any(r.challenge == c for r in results)]
    tables = {c: aggregate([r for r in results if r.challenge == c]) for c in challenges}
    types = sorted({r.scenario_type for r in results})
    header = ["log file" if group_by_file else "scenario type", "scenarios"] + [
        CHALLENGE_COLUMNS[c] for c in challenges
    ]
    rows = []
    for name in types + ["final_score"]:
        counts = {tables[c][name][1] for c in challenges if name in tables[c]}
        cells = [f"{100 * tables[c][name][0]:.2f}" if name in tables[c] else "-" for c in challenges]
        rows.append(["all" if name == "final_score" else name, str(max(counts) if counts else 0)] + cells)
    return header, rows


def seed_of(token: str) -> Optional[int]:
    """The seed of a Synth14 scenario token ``<type>_<seed>`` (None for other tokens)."""
    tail = token.rsplit("_", 1)[-1]
    return int(tail) if "/" not in token and tail.isdigit() else None


def seed_table(results: Sequence[ScenarioResult]) -> Tuple[List[str], List[List[str]]]:
    """Rows: every Synth14 seed and ``all`` (the mean over every scenario); columns: the challenges' scores x100 and,
    per challenge, the scenarios below 80."""
    challenges = [c for c in CHALLENGES if any(r.challenge == c for r in results)]
    seeds = sorted({s for s in (seed_of(r.token) for r in results) if s is not None})
    header = (
        ["seed", "scenarios"]
        + [CHALLENGE_COLUMNS[c] for c in challenges]
        + [f"{CHALLENGE_COLUMNS[c]} < 80" for c in challenges]
    )
    rows = []
    for seed in seeds + [None]:
        chosen = [r for r in results if seed is None or seed_of(r.token) == seed]
        per = {c: [r.score for r in chosen if r.challenge == c] for c in challenges}
        rows.append(
            ["all" if seed is None else str(seed), str(max(len(v) for v in per.values()))]
            + [f"{100 * statistics.fmean(per[c]):.2f}" for c in challenges]
            + [str(sum(score < 0.8 for score in per[c])) for c in challenges]
        )
    return header, rows


def worst_table(results: Sequence[ScenarioResult]) -> Tuple[List[str], List[List[str]]]:
    """Rows: every scenario type; per challenge its worst scenario's score x100 and seed (the lowest seed of a tie)."""
    challenges = [c for c in CHALLENGES if any(r.challenge == c for r in results)]
    header = ["scenario type"] + [f"worst {CHALLENGE_COLUMNS[c]} (seed)" for c in challenges]
    rows = []
    for name in sorted({r.scenario_type for r in results}):
        cells = []
        for c in challenges:
            subset = [r for r in results if r.scenario_type == name and r.challenge == c]
            worst = min(subset, key=lambda r: (r.score, seed_of(r.token) or 0, r.token)) if subset else None
            cells.append("-" if worst is None else f"{100 * worst.score:.2f} ({seed_of(worst.token)})")
        rows.append([name] + cells)
    return header, rows


def markdown(header: Sequence[str], rows: Sequence[Sequence[str]]) -> str:
    lines = ["| " + " | ".join(header) + " |", "| " + " | ".join(["---"] + ["---:"] * (len(header) - 1)) + " |"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines)


def runtime_rows(results: Sequence[ScenarioResult]) -> List[Dict[str, object]]:
    rows = []
    for challenge in CHALLENGES:
        samples = [t * 1000 for r in results if r.challenge == challenge for t in r.runtime_s]
        if not samples:
            continue
        ordered = sorted(samples)
        rows.append(
            {
                "challenge": challenge,
                "planner_calls": len(samples),
                "mean_ms": round(statistics.fmean(samples), 2),
                "median_ms": round(statistics.median(samples), 2),
                "p90_ms": round(ordered[int(0.9 * (len(ordered) - 1))], 2),
                "max_ms": round(ordered[-1], 2),
                "planner_failures": sum(r.planner_failures for r in results if r.challenge == challenge),
            }
        )
    return rows


def write_results(
    results: Sequence[ScenarioResult], out: str, per_file: bool = False, skipped: Sequence[object] = ()
) -> str:
    """Write the leaderboard, per-scenario metrics and runtime statistics; returns the leaderboard as Markdown.

    ``per_file`` (recorded logs): also ``leaderboard_files.csv`` / ``.md``, one row per log file; ``skipped``:
    :class:`~nuplan_te_planner.reallogs.SkippedWindow` entries, written to ``skipped.csv`` (the leaderboard's notes).
    Synth14 results of several seeds also give ``leaderboard_seeds.csv`` / ``.md`` (:func:`seed_table`) and
    ``worst.csv`` / ``.md`` (:func:`worst_table`).
    """
    os.makedirs(out, exist_ok=True)
    header, rows = leaderboard(results)
    with open(os.path.join(out, "leaderboard.csv"), "w", newline="") as f:
        csv.writer(f).writerows([header, *rows])
    table = markdown(header, rows)
    with open(os.path.join(out, "leaderboard.md"), "w") as f:
        f.write(table + "\n")
    if per_file:
        file_header, file_rows = leaderboard(results, group_by_file=True)
        with open(os.path.join(out, "leaderboard_files.csv"), "w", newline="") as f:
            csv.writer(f).writerows([file_header, *file_rows])
        with open(os.path.join(out, "leaderboard_files.md"), "w") as f:
            f.write(markdown(file_header, file_rows) + "\n")
    if len({seed_of(r.token) for r in results} - {None}) > 1:
        for name, (extra_header, extra_rows) in (
            ("leaderboard_seeds", seed_table(results)),
            ("worst", worst_table(results)),
        ):
            with open(os.path.join(out, f"{name}.csv"), "w", newline="") as f:
                csv.writer(f).writerows([extra_header, *extra_rows])
            with open(os.path.join(out, f"{name}.md"), "w") as f:
                f.write(markdown(extra_header, extra_rows) + "\n")
    if per_file or skipped:
        with open(os.path.join(out, "skipped.csv"), "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["file", "reason"])
            writer.writerows([[getattr(s, "path", ""), getattr(s, "reason", str(s))] for s in skipped])
    for challenge in CHALLENGES:
        subset = [r for r in results if r.challenge == challenge]
        if not subset:
            continue
        metric_names = list(subset[0].metrics)
        with open(os.path.join(out, f"metrics_{challenge}.csv"), "w", newline="") as f:
            writer = csv.writer(f)
            writer.writerow(["scenario", "scenario_type", "planner", *metric_names, "score", "planner_failures"])
            for r in subset:
                writer.writerow(
                    [
                        r.token,
                        r.scenario_type,
                        r.planner,
                        *(round(r.metrics[m], 6) for m in metric_names),
                        round(r.score, 6),
                        r.planner_failures,
                    ]
                )
    runtime = runtime_rows(results)
    if runtime:
        with open(os.path.join(out, "runtime.csv"), "w", newline="") as f:
            writer = csv.DictWriter(f, fieldnames=list(runtime[0]))
            writer.writeheader()
            writer.writerows(runtime)
    return table
