"""nuPlan's own run_simulation runs the TE planner (planner=te_gameformer) on a Synth14 scenario in all three
challenges: nuPlan's observations, LQR controller, IDM agents, metrics and aggregator, with the GeoPackage map; and
the devkit-free runner's metrics, applied to nuPlan's log of the same run, give nuPlan's score.

Skips without nuplan-devkit. About a minute per challenge on 2 cores."""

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
from nuplan_te_planner.devkit.simulation import CHALLENGES, simulation_command  # noqa: E402


@pytest.mark.parametrize("challenge", CHALLENGES)
def test_run_simulation_scores_the_te_planner(challenge, tmp_path):
    output = tmp_path / challenge
    command = simulation_command(
        challenge,
        planner="te_gameformer",
        output_dir=str(output),
        overrides=[
            "scenario_filter.scenario_types=[following_lane_with_lead]",
            "worker=sequential",
            "planner.te_gameformer.torch_threads=2",
        ],
        python=sys.executable,
    )
    env = dict(os.environ, NUPLAN_SIMULATION_ALLOW_ANY_BUILDER="1", TE_SYNTH14_MAPS_ROOT=str(tmp_path / "maps"))
    env.pop("TE_GAMEFORMER_CHECKPOINT", None)
    result = subprocess.run(command, env=env, capture_output=True, text=True, timeout=600)
    assert result.returncode == 0, result.stdout[-3000:] + result.stderr[-3000:]
    runner_report = pd.read_parquet(output / "runner_report.parquet")
    assert runner_report["succeeded"].all(), runner_report.to_string()
    scores = list(Path(output, "aggregator_metric").glob("*.parquet"))
    assert len(scores) == 1, "the challenge's aggregator wrote no score"
    table = pd.read_parquet(scores[0])
    final = table.loc[table["scenario"] == "final_score", "score"].iloc[0]
    assert 0.0 <= final <= 1.0
    assert table.loc[table["scenario"] == "following_lane_with_lead_0", "planner_name"].iloc[0] == "te_gameformer"
    # the devkit-free runner's metrics give nuPlan's score on nuPlan's own log of the run
    (row,) = crosscheck(str(output))
    assert row.challenge == challenge and row.planner == "te_gameformer"
    assert abs(row.ours - row.nuplan) < 1e-3, row
