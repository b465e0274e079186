"""Property-based fuzzing of the planner step: mutated Synth14 scenes through ``TEPlanner.plan``.

Every case (a scene of any family at several steps, one to three mutations from tests/fuzzing.py, alone and
combined) must give, unless the ego's current state is not finite (the documented ``ValueError``):

* no exception;
* a finite trajectory of at least 8 s that starts at the current pose;
* the same trajectory, bit for bit, when planned again;
* the same trajectory moved by the offset when every coordinate is moved by a UTM-scale offset (to 1 mm, headings to
  1e-4 rad);
* a reason in ``report.reasons`` for every repair and every stop, each of them also in the log.

``make test`` runs the fast profile (a few hundred cases, derandomised); ``make fuzz`` runs thousands
(``--hypothesis-profile=fuzz``) and prints the cases per mutation and the step times.
"""

from __future__ import annotations

import logging
import time

import numpy as np
import pytest
from fuzzing import CALLER_ERROR, MUTATIONS, REFUSED, REPAIR, STATS, UTM_OFFSET_M, base_scene, translated
from hypothesis import given
from hypothesis import strategies as st

from nuplan_te_planner.model.checkpoint import SHIPPED_CHECKPOINT, SHIPPED_CHECKPOINT_THRESHOLDS
from nuplan_te_planner.planner import PlannerConfig, TEPlanner
from nuplan_te_planner.scenarios.families import FAMILIES


class _Messages(logging.Handler):
    def __init__(self) -> None:
        super().__init__(logging.WARNING)
        self.messages = []

    def emit(self, record: logging.LogRecord) -> None:
        self.messages.append(record.getMessage())


@pytest.fixture(scope="module")
def planner(model):
    """The default planner: the shipped checkpoint (random weights where none is shipped), its calibrated gate."""
    if SHIPPED_CHECKPOINT.is_file():
        return TEPlanner(config=PlannerConfig(thresholds=SHIPPED_CHECKPOINT_THRESHOLDS))
    return TEPlanner(model)


def _plan(planner, scene):
    handler = _Messages()
    logger = logging.getLogger("nuplan_te_planner")
    level = logger.level  # the command line quiets the package's logger; here every warning must come through
    logger.addHandler(handler)
    logger.setLevel(logging.WARNING)
    try:
        start = time.perf_counter()
        result = planner.plan(scene)
        STATS.step_ms.append((time.perf_counter() - start) * 1000.0)
    finally:
        logger.removeHandler(handler)
        logger.setLevel(level)
    return result, handler.messages


@given(
    family=st.sampled_from(sorted(FAMILIES)),
    seed=st.sampled_from([0, 1]),
    step_offset=st.sampled_from([0, 40, 90, 140]),
    names=st.lists(st.sampled_from(sorted(MUTATIONS)), min_size=1, max_size=3, unique=True),
    data=st.data(),
)
def test_a_mutated_scene_is_planned_safely(planner, family, seed, step_offset, names, data):
    scene = base_scene(family, seed, step_offset)
    expectations = []
    for name in sorted(names, key=list(MUTATIONS).index):
        scene, expect = MUTATIONS[name](scene, data)
        expectations.append(expect)
        STATS.mutations[name] += 1
    if CALLER_ERROR in expectations:
        with pytest.raises(ValueError, match="not finite"):
            planner.plan(scene)
        STATS.outcomes["ValueError (non-finite current ego state)"] += 1
        return
    result, logged = _plan(planner, scene)
    trajectory, report = result.trajectory, result.report
    assert trajectory.is_finite()
    assert trajectory.duration_s >= 8.0 - 1e-9
    np.testing.assert_allclose(trajectory.pose[0], scene.ego.current_pose, atol=1e-9)
    if REPAIR in expectations or report.decision != "scored":
        assert report.reasons, f"{report.decision} with no reason given ({names})"
    assert all(reason in logged for reason in report.reasons), (report.reasons, logged)

    again, _ = _plan(planner, scene)
    np.testing.assert_array_equal(again.trajectory.pose, trajectory.pose)
    assert again.report.decision == report.decision

    moved, _ = _plan(planner, translated(scene, UTM_OFFSET_M))
    assert moved.report.decision == report.decision
    deviation = np.linalg.norm(moved.trajectory.pose[:, :2] - UTM_OFFSET_M - trajectory.pose[:, :2], axis=-1)
    STATS.utm_deviation_m = max(STATS.utm_deviation_m, float(deviation.max()))
    assert deviation.max() <= 1e-3, deviation.max()
    np.testing.assert_allclose(moved.trajectory.pose[:, 2], trajectory.pose[:, 2], rtol=0, atol=1e-4)
    STATS.outcomes[
        report.decision + (" (a mutation refused by the constructor)" if REFUSED in expectations else "")
    ] += 1
