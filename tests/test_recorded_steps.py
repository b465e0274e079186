"""The planner's outputs on a recorded run of Synth14 steps are those recorded before the step's speed work."""

from __future__ import annotations

import json

import numpy as np
import pytest
from recorded_steps import POSE_STRIDE, RECORD, record_steps, settings, shipped_sha256

#: Decisions and choices must not differ at all. Poses [m, rad] and totals may differ by the float32 rounding of the
#: model on another CPU or BLAS build: replayed on an AMD EPYC (AVX-512) against a record made on another machine,
#: up to 9.7e-5 m and 3.1e-7 (the default setting, whose ego-mode candidates come straight from the model).
POSE_TOLERANCE = 1e-3
TOTAL_TOLERANCE = 1e-5


@pytest.fixture(scope="module")
def recorded():
    return json.loads(RECORD.read_text())


@pytest.mark.parametrize("setting", sorted(settings()))
def test_replayed_steps_choose_and_return_what_was_recorded(recorded, setting):
    assert recorded["checkpoint_sha256"] == shipped_sha256(), (
        "the record belongs to another checkpoint than the shipped one: record it again for the new checkpoint "
        "with the code unchanged (python tests/recorded_steps.py), then make the speed change"
    )
    expected = recorded[setting]
    replayed = record_steps(settings()[setting])
    assert [(r["type"], r["step"]) for r in replayed] == [(r["type"], r["step"]) for r in expected]
    scored = 0
    for got, want in zip(replayed, expected):
        where = f"{setting} {got['type']} step {got['step']}"
        assert got["decision"] == want["decision"], where
        assert got["chosen"] == want["chosen"], where
        np.testing.assert_allclose(got["totals"], want["totals"], rtol=0, atol=TOTAL_TOLERANCE, err_msg=where)
        np.testing.assert_allclose(got["pose"], want["pose"], rtol=0, atol=POSE_TOLERANCE, err_msg=where)
        scored += got["decision"] == "scored"
    assert scored >= len(expected) // 2  # the record holds scored steps, not only stops
    assert len(replayed[0]["pose"]) == 81 // POSE_STRIDE + 1
