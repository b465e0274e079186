"""What the yielding candidates and the scorer's margins cost per planner step (run by hand).

Times the Synth14 preset's planner step against the same planner with the 2026-12-19 additions switched off (the
stopping and yielding proposals, the TTC margin, comfort over the executed history, the progress yardstick that
keeps the TTC bound) and the crossing pedestrians' hypothesis (2026-12-20), interleaved on the same scenes in one
process (the shipped checkpoint, one torch thread as in nuPlan's workers), so that the host's drift hits both alike::

    python -m nuplan_te_planner.benchmarks.yielding_ab --rounds 3
"""

from __future__ import annotations

import argparse
import logging
import statistics
import time
from dataclasses import replace
from typing import Dict, List, Optional, Sequence

import numpy as np
import torch

from nuplan_te_planner.planner import SHIPPED_CHECKPOINT_OPTIONS, PlannerConfig, TEPlanner
from nuplan_te_planner.scenarios.families import FAMILIES, generate

#: Log steps after each scenario's start that are planned (early, middle, late in the 15 s).
SCENE_STEPS = (20, 60, 100)


def without_additions(config: PlannerConfig) -> PlannerConfig:
    """``config`` with PDM-Closed's proposal grid and scorer rules (the 2026-12-19 additions, and the crossing
    pedestrians' and pulling-away hypotheses and the graded TTC of 2026-12-20, off)."""
    scorer = replace(
        config.scorer,
        progress_reference="multipliers",
        ttc_margin_s=0.0,
        comfort_history_s=0.0,
        ttc_graded_when_none_keeps=False,
    )
    proposals = replace(config.proposals, stop_deceleration_mps2=None, yield_horizon_s=None)
    return replace(config, scorer=scorer, proposals=proposals, crossings=None, pulling_away=None)


def main(argv: Optional[Sequence[str]] = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rounds", type=int, default=3, help="passes over the scenes (the order alternates)")
    parser.add_argument("--seed", type=int, default=0, help="Synth14 seed of the scenes")
    args = parser.parse_args(argv)
    logging.getLogger("nuplan_te_planner").setLevel(logging.ERROR)  # the stopping fallbacks' warnings
    torch.set_num_threads(1)
    config = PlannerConfig(**SHIPPED_CHECKPOINT_OPTIONS)
    planners = {"with": TEPlanner(config=config), "without": TEPlanner(config=without_additions(config))}
    scenes = []
    for name in sorted(FAMILIES):
        scenario = generate(name, args.seed)
        scenes += [scenario.scene(scenario.start_step + k) for k in SCENE_STEPS]
    times: Dict[str, List[float]] = {key: [] for key in planners}
    for round_index in range(args.rounds):
        order = list(planners) if round_index % 2 == 0 else list(planners)[::-1]
        for scene in scenes:
            for key in order:
                start = time.perf_counter()
                planners[key].plan(scene)
                times[key].append(time.perf_counter() - start)
    median = {key: statistics.median(values) * 1e3 for key, values in times.items()}
    mean = {key: float(np.mean(values)) * 1e3 for key, values in times.items()}
    print(f"{len(times['with'])} steps per version ({len(scenes)} scenes x {args.rounds} rounds), one torch thread")
    for label, value in (("median", median), ("mean", mean)):
        ratio = value["with"] / value["without"]
        print(
            f"{label} step: {value['with']:.1f} ms with the additions, {value['without']:.1f} ms without, x{ratio:.3f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
