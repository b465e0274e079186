"""The planner step in a child process (nuplan_te_planner.step_process): the same results as in-process, clear errors,
a dead child replaced, one child per thread."""

from __future__ import annotations

import os
import signal
import threading
from contextlib import contextmanager

import numpy as np
import pytest
import torch

from nuplan_te_planner.model.checkpoint import resolve_checkpoint
from nuplan_te_planner.planner import SHIPPED_CHECKPOINT_OPTIONS, PlannerConfig
from nuplan_te_planner.scenarios import traffic_scene
from nuplan_te_planner.scenarios.families import generate
from nuplan_te_planner.step_process import (
    PlannerSpec,
    StepProcess,
    StepProcessDied,
    StepProcessError,
    thread_step_process,
)


@contextmanager
def torch_threads(count: int):
    before = torch.get_num_threads()
    torch.set_num_threads(count)
    try:
        yield
    finally:
        torch.set_num_threads(before)


def assert_same_result(child, local):
    assert np.array_equal(child.trajectory.pose, local.trajectory.pose)
    assert np.array_equal(child.trajectory.speed_mps, local.trajectory.speed_mps)
    assert child.report.decision == local.report.decision and child.report.chosen == local.report.chosen
    assert np.array_equal(child.report.scores.total, local.report.scores.total)
    assert child.report.agent_decodes == local.report.agent_decodes
    assert np.array_equal(child.report.agent_entropy, local.report.agent_entropy)


def test_the_step_in_a_child_process_equals_the_step_in_process():
    spec = PlannerSpec(resolve_checkpoint(None), PlannerConfig(**SHIPPED_CHECKPOINT_OPTIONS), torch_threads=1)
    scenes = [traffic_scene(10, seed=3), generate("starting_left_turn", 0).scene(40)]
    with torch_threads(1):
        local = spec.build()
        child = StepProcess(spec)
        try:
            for scene in scenes:
                assert_same_result(child.plan(scene), local.plan(scene))
            # thresholds travel with the step: gate off in the child, then the spec's again
            local.set_thresholds(None)
            ungated = child.plan(scenes[0], None)
            assert_same_result(ungated, local.plan(scenes[0]))
            local.set_thresholds(spec.config.thresholds)
            gated = child.plan(scenes[0])
            assert_same_result(gated, local.plan(scenes[0]))
            assert gated.report.agent_decodes < ungated.report.agent_decodes
            # a step that raises in the child raises here, with the child's traceback; the child goes on serving
            with pytest.raises(StepProcessError, match="AttributeError") as raised:
                child.plan("not a scene")
            assert not isinstance(raised.value, StepProcessDied)
            assert_same_result(child.plan(scenes[1]), local.plan(scenes[1]))
        finally:
            child.close()
    assert not child.alive


def test_the_step_returns_the_same_numbers_at_any_blas_thread_count(monkeypatch):
    # processes that start with other BLAS thread counts (nuPlan's workers set OPENBLAS_NUM_THREADS=1) must plan the
    # same bits: multi-threaded LAPACK gave the tracker's cached fit operator 1e-12 apart, and the scores with it
    spec = PlannerSpec(resolve_checkpoint(None), PlannerConfig(**SHIPPED_CHECKPOINT_OPTIONS), torch_threads=1)
    scene = traffic_scene(10, seed=3)
    results = []
    for threads in ("1", "2"):
        monkeypatch.setenv("OPENBLAS_NUM_THREADS", threads)
        child = StepProcess(spec)
        try:
            results.append(child.plan(scene))
        finally:
            child.close()
    assert_same_result(results[1], results[0])


def test_a_child_that_cannot_build_its_planner_says_why(tmp_path):
    missing = tmp_path / "no_such_checkpoint.pth"
    with pytest.raises(FileNotFoundError, match="no_such_checkpoint.pth"):
        StepProcess(PlannerSpec(str(missing), PlannerConfig(), torch_threads=1))
    broken = tmp_path / "broken.pth"
    broken.write_bytes(b"not a state dict")
    with pytest.raises(StepProcessError, match="broken.pth"):
        StepProcess(PlannerSpec(str(broken), PlannerConfig(), torch_threads=1))


def test_a_dead_child_is_reported_and_replaced_and_each_thread_has_its_own():
    spec = PlannerSpec(None, PlannerConfig(), seed=0, torch_threads=1)  # random weights: a quick start
    scene = traffic_scene(5, seed=1)
    first = thread_step_process(spec)
    assert thread_step_process(spec) is first  # kept for the thread's later planners
    os.kill(first.pid, signal.SIGKILL)
    with pytest.raises(StepProcessDied):
        first.plan(scene)
    second = thread_step_process(spec)
    assert second is not first and second.alive and second.pid != first.pid
    assert second.plan(scene).trajectory.is_finite()

    other = {}

    def in_another_thread():
        other["child"] = thread_step_process(spec)
        other["result"] = other["child"].plan(scene)

    thread = threading.Thread(target=in_another_thread)
    thread.start()
    thread.join()
    assert other["child"] is not second and other["child"].pid != second.pid
    assert np.array_equal(other["result"].trajectory.pose, second.plan(scene).trajectory.pose)
    other["child"].close()
    second.close()
