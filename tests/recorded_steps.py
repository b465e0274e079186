"""A recorded run of planner steps on Synth14: what the speed work must leave unchanged.

``python tests/recorded_steps.py`` records, with the shipped checkpoint and two planner settings (the Synth14 preset
and the default config), one planner instance per setting stepping through consecutive log steps of every Synth14
type (seed 0), each step's decision, chosen candidate, candidate totals and returned trajectory (every 5th pose),
into ``tests/data/recorded_steps.json``. ``tests/test_recorded_steps.py`` replays the same steps and compares.
The file was recorded with the planner as it was before the step's speed work (caching of the map geometry, the
per-stage timings), so the test holds that work to the old outputs. It names the checkpoint's sha256: shipping
another checkpoint changes the outputs, and the record is then made again (with the code unchanged) for it. A fix
that is meant to change what the planner does (not speed work) is recorded anew in the same commit, which says so:
the route path's first lane and the proposals' geometry at junction turns (2026-12-18) were, and so were the
scorer's progress yardstick, TTC margin and comfort over the executed history and the stopping, yielding and
distance-blended proposals (2026-12-19), and the crossing pedestrians' hypothesis (2026-12-20). The graded TTC, the
comfort history cut at the simulation's start and the pulling-away hypothesis (2026-12-20) left the record as it was;
the junction-entry hypothesis and the proposals' speed cap in curves (2026-12-20) were recorded anew together.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Dict, List

import numpy as np

RECORD = Path(__file__).parent / "data" / "recorded_steps.json"
LOG_STEPS = (40, 41, 42)
POSE_STRIDE = 5
SEED = 0


def settings() -> Dict[str, Dict[str, object]]:
    from nuplan_te_planner.planner import SHIPPED_CHECKPOINT_OPTIONS

    return {
        # in float32 (the preset's "auto" is bfloat16 on CPUs that have it): the record holds on every machine
        "synth14_preset": {**SHIPPED_CHECKPOINT_OPTIONS, "precision": "32"},
        "default": {},
    }


def shipped_sha256() -> str:
    """The sha256 of the shipped checkpoint the steps are recorded with (a new checkpoint needs a new record)."""
    from nuplan_te_planner.model.checkpoint import SHIPPED_CHECKPOINT, file_sha256

    return file_sha256(SHIPPED_CHECKPOINT)


def record_steps(setting: Dict[str, object]) -> List[Dict[str, object]]:
    """One planner (shipped checkpoint) through ``LOG_STEPS`` of every type, in order: the cache sees repeats."""
    import torch

    from nuplan_te_planner.planner import PlannerConfig, TEPlanner
    from nuplan_te_planner.scenarios.families import FAMILIES, generate

    torch.set_num_threads(1)
    planner = TEPlanner(config=PlannerConfig(**setting))
    rows = []
    for name in sorted(FAMILIES):
        scenario = generate(name, SEED)
        for step in LOG_STEPS:
            result = planner.plan(scenario.scene(step))
            report = result.report
            rows.append(
                {
                    "type": name,
                    "step": step,
                    "decision": report.decision,
                    "chosen": report.chosen,
                    "totals": [] if report.scores is None else [float(v) for v in report.scores.total],
                    "pose": result.trajectory.pose[::POSE_STRIDE].tolist(),
                }
            )
    return rows


def main() -> None:
    import logging

    logging.getLogger("nuplan_te_planner").setLevel(logging.ERROR)
    record: Dict[str, object] = {"checkpoint_sha256": shipped_sha256()}
    record.update({name: record_steps(setting) for name, setting in settings().items()})
    RECORD.parent.mkdir(exist_ok=True)
    RECORD.write_text(json.dumps(record, indent=None, separators=(",", ":")) + "\n")
    print(f"wrote {RECORD}: {sum(len(v) for v in record.values() if isinstance(v, list))} steps")


if __name__ == "__main__":
    sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
    np.set_printoptions(precision=17)
    main()
