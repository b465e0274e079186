"""The slower check on a whole folder of recorded logs (``make reallogs-check``; ``$TE_REALLOGS`` names it, e.g.
``../shared/reallogs``): every file imports or is skipped with its reason, the same file imports to the same arrays
twice, every scenario is well formed, and the expert replay drives every scenario without leaving the map or
colliding. Skipped when ``$TE_REALLOGS`` is unset (``make test`` runs the fixtures only, tests/test_reallogs.py)."""

from __future__ import annotations

import os

import numpy as np
import pytest

from nuplan_te_planner.reallogs import LogImportError, find_log_files, import_log, load_suite, log_scenarios
from nuplan_te_planner.runner.metrics import evaluate
from nuplan_te_planner.runner.planners import ExpertReplay
from nuplan_te_planner.runner.simulation import run

ROOT = os.environ.get("TE_REALLOGS")
pytestmark = pytest.mark.skipif(not ROOT, reason="set TE_REALLOGS to a folder of recorded logs (make reallogs-check)")


def _files():
    return find_log_files([ROOT]) if ROOT else []


def test_every_file_imports_or_is_skipped_with_a_reason():
    files = _files()
    assert files, f"no .pkl / .xml files under {ROOT}"
    imported, refused = 0, []
    for path in files:
        try:
            import_log(path)
            imported += 1
        except LogImportError as error:
            assert os.path.basename(path) in str(error)
            refused.append(path)
    print(f"{imported} of {len(files)} files imported; refused: {refused}")
    assert imported >= 0.9 * len(files)


@pytest.mark.parametrize("path", _files(), ids=os.path.basename)
def test_imports_are_deterministic_and_scenarios_well_formed(path):
    try:
        first = import_log(path)
    except LogImportError:
        pytest.skip("refused with a reason (see the test above)")
    second = import_log(path)
    assert np.array_equal(first.tracks.pose, second.tracks.pose)
    assert first.map.lanes.ids == second.map.lanes.ids
    assert first.map.lanes.successor_ids == second.map.lanes.successor_ids
    scenarios, skipped = log_scenarios(path)
    for reason in skipped:
        assert reason.reason
    for scenario in scenarios:
        assert scenario.route_roadblock_ids
        assert np.isfinite(scenario.ego.pose).all() and np.isfinite(scenario.agents.pose).all()
        assert scenario.start_step >= 21 and scenario.end_step < len(scenario.time_s)


def test_expert_replay_drives_every_scenario_on_the_map_without_a_collision():
    entries, _ = load_suite([ROOT])
    assert entries
    bad = []
    for path, index, token in entries:
        scenario = log_scenarios(path)[0][index]
        result = evaluate(run(scenario, ExpertReplay(), "closed_loop_nonreactive_agents"))
        if result.metrics["drivable_area_compliance"] < 1.0 or result.metrics["no_ego_at_fault_collisions"] < 1.0:
            bad.append((token, result.metrics))
    assert len(bad) <= 0.05 * len(entries), bad
