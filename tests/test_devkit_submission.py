"""The leaderboard's path: nuPlan's submission server (run_submission_planner.py) and RemotePlanner over gRPC on
localhost, as the devkit's docker-compose.yml connects the two containers.

One Synth14 scenario through the server gives the in-process run's score and trajectories; a server killed in the
middle of a run gives a failed simulation, not a hang, and leaves no process or port behind; maps written to one
root are found by name, as the server finds them. Skips without nuplan-devkit, grpcio or docker (the Python package
that remote_planner.py imports). About two minutes on 2 cores."""

from __future__ import annotations

import os
import socket
import subprocess
import time

import numpy as np
import pytest

pytest.importorskip("nuplan", reason="nuplan-devkit is not installed (see README, section nuPlan)")
pytest.importorskip("geopandas", reason="geopandas (a nuplan-devkit dependency) is not installed")
pytest.importorskip("grpc", reason="grpcio (the submission protocol's transport) is not installed")
pytest.importorskip("docker", reason="the docker package (imported by nuPlan's remote_planner.py) is not installed")
pd = pytest.importorskip("pandas")

from nuplan_te_planner.devkit.gpkg import MAP_LOCATIONS, MAP_VERSION, write_map  # noqa: E402
from nuplan_te_planner.devkit.submission_check import (  # noqa: E402
    PORT_VARIABLE,
    REMOTE_PLANNER,
    SubmissionServer,
    challenge_command,
    check_passed,
    protocol_environment,
    submission_check,
    write_synth14_maps,
)
from nuplan_te_planner.scenarios.families import generate  # noqa: E402

PRESET = "te_gameformer_synth14"
#: a junction with traffic lights and agents (lights and the route travel through the protocol)
SCENARIO_TYPE = "starting_straight_traffic_light_intersection_traversal"


def _port_is_closed(port: int) -> bool:
    with socket.socket() as probe:
        return probe.connect_ex(("127.0.0.1", port)) != 0


def test_two_maps_in_one_root_are_served_by_name_as_the_submission_server_builds_them(tmp_path):
    from nuplan.common.actor_state.state_representation import Point2D
    from nuplan.common.maps.map_manager import MapManager
    from nuplan.common.maps.maps_datatypes import SemanticMapLayer
    from nuplan.common.maps.nuplan_map.map_factory import NuPlanMapFactory
    from nuplan.database.maps_db.gpkg_mapsdb import GPKGMapsDB

    scenarios = [generate("starting_left_turn", 0), generate("following_lane_with_lead", 0)]
    exports = [write_map(s.map, str(tmp_path), map_name=s.token) for s in scenarios]
    assert [e.location for e in exports] == [s.token for s in scenarios]
    # as nuplan/submission/submission_planner.py builds its map manager from $NUPLAN_DATA_ROOT/maps
    manager = MapManager(NuPlanMapFactory(GPKGMapsDB(map_version=MAP_VERSION, map_root=str(tmp_path))))
    layers = [SemanticMapLayer.LANE, SemanticMapLayer.LANE_CONNECTOR]
    counts = []
    for scenario, export in zip(scenarios, exports):
        served = manager.get_map(scenario.token)
        assert served.map_name == scenario.token
        x, y = scenario.ego.pose[scenario.start_step, :2]
        everything = served.get_proximal_map_objects(Point2D(float(x), float(y)), 1.0e4, layers)
        ids = {obj.id for layer in layers for obj in everything[layer]}
        assert ids == {str(fid) for fid in export.lane_fid.values()}  # this scenario's lanes, all of them
        counts.append(len(ids))
    assert counts[0] != counts[1]  # two different maps, each found by its own name
    with pytest.raises(ValueError, match="nuPlan's locations"):
        write_map(scenarios[0].map, str(tmp_path), map_name=MAP_LOCATIONS[0])
    with pytest.raises(ValueError, match="folder name"):
        write_map(scenarios[0].map, str(tmp_path), map_name="../elsewhere")


def test_one_scenario_through_the_submission_server_scores_and_drives_as_in_process(tmp_path):
    result = submission_check(
        str(tmp_path), PRESET, ["closed_loop_nonreactive_agents"], seed=0, scenario_types=[SCENARIO_TYPE]
    )
    assert not result["failed"], result["failed"]
    (row,) = result["rows"]
    assert row.scenario == f"{SCENARIO_TYPE}_0" and row.steps > 100
    assert row.equal, (row.in_process, row.remote)
    assert row.max_distance_m <= 1e-6, row
    assert check_passed(result)
    steps = result["steps"]["closed_loop_nonreactive_agents"]
    assert steps["remote"]["RemotePlanner"]["succeeded"] == 1
    assert (tmp_path / "submission_server.log").read_text().count("Planner initialized") >= 1


def test_a_server_killed_mid_run_fails_the_simulation_instead_of_hanging(tmp_path):
    maps_root = str(tmp_path / "maps")
    write_synth14_maps(maps_root, 0, [SCENARIO_TYPE, "starting_left_turn"])
    server = SubmissionServer(
        PRESET, str(tmp_path), str(tmp_path / "server.log"), overrides=[f"planner.{PRESET}.torch_threads=1"]
    )
    with server:
        env = dict(
            os.environ,
            NUPLAN_SIMULATION_ALLOW_ANY_BUILDER="1",
            **protocol_environment(),
            **{PORT_VARIABLE: str(server.port)},
        )
        command = challenge_command(
            "closed_loop_nonreactive_agents",
            REMOTE_PLANNER,
            str(tmp_path / "remote"),
            maps_root,
            0,
            [SCENARIO_TYPE, "starting_left_turn"],
        )
        log_path = tmp_path / "simulation.log"
        with open(log_path, "w") as log:  # a file, not a pipe: a full pipe would stall the simulation
            simulation = subprocess.Popen(command, env=env, stdout=log, stderr=subprocess.STDOUT)
        deadline = time.monotonic() + 300
        while "Planner initialized" not in server.log_tail(400) and time.monotonic() < deadline:
            assert simulation.poll() is None, log_path.read_text()[-3000:]
            time.sleep(0.5)
        time.sleep(3.0)  # a few steps into the first scenario
        server.stop()
        assert not server.alive()
        try:
            simulation.wait(timeout=600)
        except subprocess.TimeoutExpired:
            simulation.kill()
            pytest.fail("run_simulation hung after the submission server died")
    output = log_path.read_text()
    assert _port_is_closed(server.port)
    report = pd.read_parquet(tmp_path / "remote" / "closed_loop_nonreactive_agents" / "runner_report.parquet")
    assert len(report) == 2, output[-3000:]
    assert not report["succeeded"].any(), report.to_string()
    assert np.all(report["error_message"].astype(str).str.len() > 0)
