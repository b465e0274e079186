"""nuPlan's own run_simulation on recorded logs (scenario_builder=reallogs): the fixtures' scenarios served with
their exported maps; nuPlan's log replay of the expert scores as a replayed expert should, the TE planner runs every
step, and the devkit-free runner's metrics give nuPlan's scores on nuPlan's own logs (crosscheck).

Skips without nuplan-devkit. About a minute per run on 2 cores."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

pytest.importorskip("nuplan", reason="nuplan-devkit is not installed (see README, section nuPlan)")
pytest.importorskip("geopandas", reason="geopandas (a nuplan-devkit dependency) is not installed")
pd = pytest.importorskip("pandas")

from nuplan_te_planner.devkit.crosscheck import crosscheck  # noqa: E402
from nuplan_te_planner.devkit.simulation import simulation_command  # noqa: E402

DATA = Path(__file__).parent / "data" / "reallogs"


def _run(tmp_path: Path, planner: str, challenge: str, data: Path, extra=()) -> Path:
    output = tmp_path / challenge
    command = simulation_command(
        challenge,
        planner=planner,
        output_dir=str(output),
        scenario_builder="reallogs",
        scenario_filter="reallogs",
        overrides=[
            f"scenario_builder.data_root={data}",
            f"scenario_builder.maps_root={tmp_path / 'maps'}",
            "worker=sequential",
            *extra,
        ],
        python=sys.executable,
    )
    env = dict(os.environ, NUPLAN_SIMULATION_ALLOW_ANY_BUILDER="1")
    env.pop("TE_GAMEFORMER_CHECKPOINT", None)
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=900)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    report = pd.read_parquet(output / "runner_report.parquet")
    assert len(report) and report["succeeded"].all(), report.to_string()
    return output


def _final_score(output: Path, planner: str) -> float:
    (scores,) = list(Path(output, "aggregator_metric").glob("*.parquet"))
    table = pd.read_parquet(scores)
    rows = table[(table["scenario"] == "final_score") & (table["planner_name"] == planner)]
    return float(rows["score"].iloc[0])


def test_log_replay_scores_as_the_expert_in_nuplan_and_the_crosscheck_agrees(tmp_path):
    output = _run(tmp_path, "log_future_planner", "closed_loop_nonreactive_agents", DATA)
    assert _final_score(output, "LogFuturePlanner") >= 0.9
    rows = crosscheck(str(output))
    assert len(rows) == 3  # the fixtures' three scenarios (one is too short for a window)
    for row in rows:
        assert abs(row.ours - row.nuplan) < 1e-3, row


def test_te_planner_runs_a_recorded_log_in_nuplan_with_reactive_agents(tmp_path):
    output = _run(
        tmp_path,
        "te_gameformer_synth14",
        "closed_loop_reactive_agents",
        DATA / "ngsim",
        ["scenario_filter.log_names=[ngsim__USA_US101-1_1_T-1]", "planner.te_gameformer_synth14.torch_threads=2"],
    )
    assert 0.0 <= _final_score(output, "te_gameformer_synth14") <= 1.0
