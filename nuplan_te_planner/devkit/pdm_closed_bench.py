"""The TE planner and PDM-Closed side by side inside nuPlan's ``run_simulation`` (run by hand, never a dependency).

A benchmark that runs nuPlan, so it lives in the adapter package (the core and ``benchmarks`` import nothing of
nuPlan's; ``make bench`` runs without the devkit).

Both planners run in one ``run_simulation`` call (``planner=[<te preset>,pdm_closed_planner]``) on the same Synth14
scenarios with the same worker and thread settings, so that the host's load falls on both alike; the script then
prints each planner's nuPlan score and step times from nuPlan's own files: ``runner_report.parquet`` holds, per
simulation, the median and mean of the planner's ``compute_trajectory`` times; the aggregator's parquet the scores.

Needs nuplan-devkit and tuplan_garage (PDM-Closed's code, from github.com/autonomousvision/tuplan_garage, installed
by the user next to the devkit: ``pip install --no-deps -e <tuplan_garage checkout>``; docs/nuplan.md). Neither
is a dependency of this package and no code of theirs is part of it. Example::

    python -m nuplan_te_planner.devkit.pdm_closed_bench --out results/pdm_side_by_side
    python -m nuplan_te_planner.devkit.pdm_closed_bench --data ../shared/reallogs --out results/pdm_reallogs

``--worker`` picks nuPlan's worker, or several in turn (``--worker sequential thread_pool ray``: each run goes to
``<out>/<worker>/<challenge>`` and one table per worker follows, with the TE / PDM-Closed ratio under each):
``sequential``; ``thread_pool`` (``single_machine_thread_pool``, ``--workers`` threads of one process, where the
planners share the interpreter's lock); ``ray`` (``ray_distributed`` with ``--workers`` threads per node: worker
processes). Without ``--worker``: the thread pool when ``--workers`` > 1, else sequential.

Step figures: per simulation nuPlan keeps the median of its steps' ``compute_trajectory`` time; the table gives the
median and the 90th percentile of those per-simulation medians over the scenarios, and the mean of the per-simulation
means.
"""

from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
from pathlib import Path
from typing import Dict, List, Optional, Sequence

import numpy as np

from nuplan_te_planner.devkit.simulation import one_blas_thread_environment, simulation_command

PDM_CLOSED = "pdm_closed_planner"  # its config name
#: ``--worker`` choices: nuPlan's worker configs.
WORKER_KINDS = ("sequential", "thread_pool", "ray")
PDM_CLOSED_NAME = "PDMClosedPlanner"  # the name nuPlan's reports give it (the planner's name())
#: tuplan_garage's Hydra config packages (its planner configs and the scenario filters they refer to).
TUPLAN_GARAGE_SEARCH_PATH = (
    "pkg://tuplan_garage.planning.script.config.common",
    "pkg://tuplan_garage.planning.script.config.simulation",
)


def side_by_side_command(
    out: str,
    challenge: str,
    te_planner: str,
    workers: int,
    torch_threads: int,
    overrides: Sequence[str] = (),
    scenario_builder: str = "synth14",
    scenario_filter: str = "synth14",
    worker_kind: Optional[str] = None,
) -> List[str]:
    """The ``run_simulation`` argv that runs the TE preset and PDM-Closed on the same scenarios and workers; the
    output goes to ``<out>/<challenge>`` (nuPlan's aggregator only scores metric files whose path names it).

    :param worker_kind: one of :data:`WORKER_KINDS` (None: ``thread_pool`` when ``workers`` > 1, else
        ``sequential``); ``workers`` is the thread pool's threads or Ray's threads per node.
    """
    if worker_kind is None:
        worker_kind = "thread_pool" if workers > 1 else "sequential"
    if worker_kind not in WORKER_KINDS:
        raise ValueError(f"worker_kind must be one of {WORKER_KINDS}, got {worker_kind!r}")
    worker = {
        "sequential": ["worker=sequential"],
        "thread_pool": ["worker=single_machine_thread_pool", f"worker.max_workers={workers}"],
        "ray": ["worker=ray_distributed", f"worker.threads_per_node={workers}"],
    }[worker_kind]
    return simulation_command(
        challenge,
        planner=f"[{te_planner},{PDM_CLOSED}]",
        output_dir=os.path.abspath(os.path.join(out, challenge)),
        scenario_builder=scenario_builder,
        scenario_filter=scenario_filter,
        overrides=[*worker, f"planner.{te_planner}.torch_threads={torch_threads}", *overrides],
        extra_search_path=TUPLAN_GARAGE_SEARCH_PATH,
    )


def read_results(out: str) -> Dict[str, Dict[str, float]]:
    """Per planner (by nuPlan's name for it): nuPlan's final score and the step-time figures of the module
    docstring [ms], from one ``run_simulation`` output directory."""
    import pandas as pd

    root = Path(out)
    runs = pd.read_parquet(root / "runner_report.parquet")
    scores = pd.read_parquet(sorted((root / "aggregator_metric").glob("*.parquet"))[0])
    table: Dict[str, Dict[str, float]] = {}
    for planner, rows in runs.groupby("planner_name"):
        medians = 1000.0 * rows["compute_trajectory_runtimes_median"].to_numpy(dtype=np.float64)
        final = scores[(scores["planner_name"] == planner) & (scores["scenario"] == "final_score")]
        table[str(planner)] = {
            "simulations": float(len(rows)),
            "succeeded": float(rows["succeeded"].sum()),
            "score": float(final["score"].iloc[0]) if len(final) else float("nan"),
            "step_median_ms": float(np.median(medians)),
            "step_p90_ms": float(np.percentile(medians, 90)),
            "step_mean_ms": float(1000.0 * rows["compute_trajectory_runtimes_mean"].mean()),
        }
    return table


def format_table(table: Dict[str, Dict[str, float]], te_planner: str) -> str:
    lines = [
        "| planner | simulations | score x100 | step median ms | step p90 ms | step mean ms |",
        "| --- | ---: | ---: | ---: | ---: | ---: |",
    ]
    for planner, row in table.items():
        lines.append(
            f"| {planner} | {int(row['succeeded'])}/{int(row['simulations'])} | {100 * row['score']:.2f} | "
            f"{row['step_median_ms']:.1f} | {row['step_p90_ms']:.1f} | {row['step_mean_ms']:.1f} |"
        )
    if te_planner in table and PDM_CLOSED_NAME in table:
        te, pdm = table[te_planner], table[PDM_CLOSED_NAME]
        lines.append(
            f"\nTE / PDM-Closed: step median {te['step_median_ms'] / pdm['step_median_ms']:.2f}, "
            f"p90 {te['step_p90_ms'] / pdm['step_p90_ms']:.2f}, mean {te['step_mean_ms'] / pdm['step_mean_ms']:.2f}"
        )
    return "\n".join(lines)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", default="results/pdm_side_by_side")
    parser.add_argument("--challenge", default="closed_loop_nonreactive_agents")
    parser.add_argument(
        "--te-planner",
        default=None,
        help="the TE planner's preset (default: te_gameformer_synth14, te_gameformer_reallogs with --data)",
    )
    parser.add_argument(
        "--workers", type=int, default=2, help="the thread pool's threads / Ray's threads per node (default 2)"
    )
    parser.add_argument(
        "--worker",
        nargs="+",
        choices=WORKER_KINDS,
        default=None,
        help="nuPlan's worker(s), run in turn (default: thread_pool when --workers > 1, else sequential)",
    )
    parser.add_argument("--torch-threads", type=int, default=1, help="torch threads of the TE planner")
    parser.add_argument("--read-only", action="store_true", help="only read the results of an earlier run")
    parser.add_argument(
        "--data",
        nargs="+",
        default=None,
        metavar="PATH",
        help="recorded logs (ScenarioNet / CommonRoad files or folders) instead of Synth14: scenario_builder=reallogs",
    )
    parser.add_argument("overrides", nargs="*", help="further Hydra overrides, verbatim")
    args = parser.parse_args(argv)
    if args.te_planner is None:
        args.te_planner = "te_gameformer_reallogs" if args.data else "te_gameformer_synth14"
    # one worker: its run in <out>/<challenge> (as before --worker existed); several: <out>/<worker>/<challenge>
    kinds = args.worker or [None]
    outs = {kind: args.out if len(kinds) == 1 else os.path.join(args.out, kind) for kind in kinds}
    for kind in kinds:
        if args.read_only:
            continue
        builder, scenario_filter, overrides = "synth14", "synth14", list(args.overrides)
        if args.data:
            builder = scenario_filter = "reallogs"
            overrides.append(f"scenario_builder.data_root='{','.join(os.path.abspath(p) for p in args.data)}'")
            if args.challenge == "open_loop_boxes":
                overrides.append("scenario_builder.min_future_s=8.0")
        command = side_by_side_command(
            outs[kind],
            args.challenge,
            args.te_planner,
            args.workers,
            args.torch_threads,
            overrides,
            scenario_builder=builder,
            scenario_filter=scenario_filter,
            worker_kind=kind,
        )
        env = dict(os.environ, NUPLAN_SIMULATION_ALLOW_ANY_BUILDER="1", **one_blas_thread_environment())
        print(" ".join(shlex.quote(part) for part in command), flush=True)
        status = subprocess.run(command, env=env).returncode
        if status:
            return status
    for kind in kinds:
        if kind is not None:
            threads = "" if kind == "sequential" else f" ({args.workers} threads)"
            print(f"\n### worker: {kind}{threads}")
        print(format_table(read_results(os.path.join(outs[kind], args.challenge)), args.te_planner))
    return 0


if __name__ == "__main__":
    sys.exit(main())
