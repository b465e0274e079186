"""Recorded logs: safe loading, the two importers, scenario windows, bad input, and the runner on real fixtures."""

from __future__ import annotations

import os
import pickle
import shutil

import numpy as np
import pytest

from nuplan_te_planner.reallogs import LogImportError, find_log_files, import_log, load_suite, log_scenarios
from nuplan_te_planner.reallogs.log import hold_unobserved
from nuplan_te_planner.reallogs.safe_pickle import RefusedPickleError, load_pickle
from nuplan_te_planner.reallogs.scenarios import WindowConfig, scenarios_of_log
from nuplan_te_planner.runner.metrics import evaluate
from nuplan_te_planner.runner.planners import ExpertReplay
from nuplan_te_planner.runner.simulation import CHALLENGES, run
from nuplan_te_planner.scene import AgentType, TrafficLightStatus

DATA = os.path.join(os.path.dirname(__file__), "data", "reallogs")
NUSCENES = os.path.join(DATA, "nuscenes", "sd_nuscenes_v1.0-mini_scene-0757_trimmed.pkl")
NGSIM_2018A = os.path.join(DATA, "ngsim", "USA_US101-1_1_T-1.xml")
NGSIM_2018B = os.path.join(DATA, "ngsim", "USA_US101-3_3_T-1.xml")
NGSIM_2020A = os.path.join(DATA, "ngsim", "USA_Peach-4_8_T-1.xml")


class _Hostile:
    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.makedirs, (self.marker,))


def test_hostile_pickle_is_refused_before_anything_runs(tmp_path):
    marker = str(tmp_path / "ran")
    path = tmp_path / "hostile.pkl"
    path.write_bytes(pickle.dumps({"tracks": {}, "payload": _Hostile(marker)}))
    with pytest.raises(RefusedPickleError, match=r"hostile\.pkl.*os\.makedirs|hostile\.pkl.*posix"):
        load_pickle(str(path))
    assert not os.path.exists(marker)
    with pytest.raises(LogImportError, match="refused"):  # the importer's error names the file and the class
        import_log(str(path))
    assert not os.path.exists(marker)


def test_allowed_pickle_content_loads(tmp_path):
    from collections import defaultdict

    data = {"a": np.arange(3.0), "b": defaultdict(list, {"x": [1, 2]}), "c": (np.float32(1.5), {1, 2})}
    path = tmp_path / "ok.pkl"
    path.write_bytes(pickle.dumps(data))
    loaded = load_pickle(str(path))
    assert np.array_equal(loaded["a"], data["a"]) and loaded["b"]["x"] == [1, 2] and loaded["c"][1] == {1, 2}


@pytest.mark.parametrize("content", [b"", b"\x80\x04\x95", b"not a pickle at all"])
def test_empty_truncated_or_corrupt_pickles_give_clear_errors(tmp_path, content):
    path = tmp_path / "bad.pkl"
    path.write_bytes(content)
    with pytest.raises(LogImportError, match="bad.pkl"):
        import_log(str(path))


def test_corrupt_xml_and_unknown_formats_give_clear_errors(tmp_path):
    bad = tmp_path / "bad.xml"
    bad.write_text("<commonRoad commonRoadVersion='2018a'><lanelet id='1'>")
    with pytest.raises(LogImportError, match="bad.xml"):
        import_log(str(bad))
    bomb = tmp_path / "bomb.xml"
    bomb.write_text(
        '<?xml version="1.0"?><!DOCTYPE r [<!ENTITY a "aaaa"><!ENTITY b "&a;&a;&a;">]><commonRoad>&b;</commonRoad>'
    )
    with pytest.raises(LogImportError, match="bomb.xml"):
        import_log(str(bomb))
    with pytest.raises(LogImportError, match="unknown log format"):
        import_log(str(tmp_path / "log.txt"))


def test_a_run_of_many_files_skips_the_bad_ones_with_their_reasons(tmp_path):
    shutil.copy(NUSCENES, tmp_path / "good.pkl")
    (tmp_path / "empty.pkl").write_bytes(b"")
    (tmp_path / "hostile.pkl").write_bytes(pickle.dumps(_Hostile(str(tmp_path / "ran"))))
    (tmp_path / "nolanes.pkl").write_bytes(pickle.dumps({"tracks": {"a": {}}, "map_features": {}, "metadata": {}}))
    entries, skipped = load_suite([str(tmp_path)])
    assert [os.path.basename(e[0]) for e in entries] == ["good.pkl"]
    reasons = {os.path.basename(s.path): s.reason for s in skipped}
    assert set(reasons) == {"empty.pkl", "hostile.pkl", "nolanes.pkl"}
    assert "empty" in reasons["empty.pkl"] and "refused" in reasons["hostile.pkl"]
    assert not os.path.exists(tmp_path / "ran")


def test_nuscenes_description_imports_deterministically_with_its_quirks_handled():
    first, second = import_log(NUSCENES), import_log(NUSCENES)
    assert first.source == "nuscenes" and first.sdc_track == "ego"
    for a, b in (
        (first.tracks.pose, second.tracks.pose),
        (first.map.lanes.centerlines.points_xy, second.map.lanes.centerlines.points_xy),
    ):
        assert np.array_equal(a, b)
    assert first.map.lanes.ids == second.map.lanes.ids
    assert first.map.lanes.successor_ids == second.map.lanes.successor_ids
    assert first.map.lanes.roadblock_ids == second.map.lanes.roadblock_ids
    ego = first.tracks.track_tokens.index("ego")
    length, width = first.tracks.size[0, ego]
    assert length > width  # the swapped ego box is put right
    assert any(len(s) for s in first.map.lanes.successor_ids)  # connectivity rebuilt from geometry
    assert first.map.lanes.polygons is not None and len(first.map.lanes.polygons) == len(first.map.lanes)
    assert np.isfinite(first.tracks.pose).all() and np.isfinite(first.tracks.velocity).all()


def test_commonroad_versions_import_with_lanes_agents_and_light_cycles():
    for path in (NGSIM_2018A, NGSIM_2018B, NGSIM_2020A):
        log = import_log(path)
        assert log.source == "ngsim" and log.sdc_track is None
        assert len(log.map.lanes) > 0 and len(log.tracks) > 0
        assert set(np.unique(log.tracks.agent_type)) <= {int(t) for t in AgentType}
    assert any(len(s) for s in import_log(NGSIM_2020A).map.lanes.successor_ids)
    lights = import_log(NGSIM_2020A).lights
    assert lights, "the 2020a file's light cycles give light states"
    states = np.concatenate(list(lights.values()))
    assert int(TrafficLightStatus.RED) in states and len(set(states.tolist())) >= 2


def _waymo_like(tmp_path):
    """A ScenarioDescription as ScenarioNet writes Waymo: connectivity, neighbours, half widths, a light per lane."""
    t = 91
    xs = np.linspace(0.0, 60.0, t)
    ego = {
        "type": "VEHICLE",
        "state": {
            "position": np.stack([xs, np.zeros(t), np.zeros(t)], 1),
            "heading": np.zeros(t),
            "velocity": np.stack([np.full(t, 6.0), np.zeros(t)], 1),
            "valid": np.ones(t, bool),
            "length": np.full((t, 1), 4.8),
            "width": np.full((t, 1), 2.0),
            "height": np.full((t, 1), 1.5),
        },
    }
    gap = dict(
        ego,
        state=dict(
            ego["state"],
            position=ego["state"]["position"] + [[20.0, 3.5, 0.0]],
            valid=np.r_[np.ones(30, bool), np.zeros(10, bool), np.ones(t - 40, bool)],
        ),
    )
    lane = lambda x0, x1, y: np.stack([np.linspace(x0, x1, 21), np.full(21, y), np.zeros(21)], 1)  # noqa: E731
    features = {
        "1": {
            "type": "LANE_SURFACE_STREET",
            "polyline": lane(-20, 40, 0),
            "entry_lanes": [],
            "exit_lanes": [2],
            "left_neighbor": [{"feature_id": "3"}],
            "right_neighbor": [],
            "width": np.full((21, 2), 1.75),
            "speed_limit_mph": 30.0,
            "interpolating": False,
        },
        "2": {
            "type": "LANE_SURFACE_STREET",
            "polyline": lane(40, 120, 0),
            "entry_lanes": [1],
            "exit_lanes": [4],
            "left_neighbor": [],
            "right_neighbor": [],
            "width": np.full((21, 2), 1.75),
            "interpolating": True,
        },
        "4": {
            "type": "LANE_SURFACE_STREET",
            "polyline": lane(120, 200, 0),
            "entry_lanes": [2],
            "exit_lanes": [],
            "left_neighbor": [],
            "right_neighbor": [],
            "width": np.full((21, 2), 1.75),
            "interpolating": False,
        },
        "3": {
            "type": "LANE_SURFACE_STREET",
            "polyline": lane(-20, 120, 3.5),
            "entry_lanes": [],
            "exit_lanes": [],
            "left_neighbor": [],
            "right_neighbor": [{"feature_id": "1"}],
            "width": np.full((21, 2), 1.75),
            "interpolating": False,
        },
        "9": {"type": "CROSSWALK", "polygon": np.array([[50.0, -2], [53, -2], [53, 6], [50, 6]])},
    }
    light = {
        "type": "TRAFFIC_LIGHT",
        "lane": 2,
        "state": {"object_state": ["LANE_STATE_GO"] * 50 + ["LANE_STATE_STOP"] * 41},
        "stop_point": np.array([40.0, 0.0, 0.0]),
    }
    data = {
        "id": "w1",
        "version": "v1.2",
        "length": t,
        "metadata": {"dataset": "waymo", "sdc_id": "7", "sample_rate": 0.1},
        "tracks": {"7": ego, "8": gap},
        "map_features": features,
        "dynamic_map_states": {"2": light},
    }
    path = tmp_path / "sd_waymo_test.pkl"
    path.write_bytes(pickle.dumps(data))
    return str(path)


def test_waymo_style_connectivity_neighbours_widths_and_lights(tmp_path):
    log = import_log(_waymo_like(tmp_path))
    lanes = log.map.lanes
    k = {lane_id: i for i, lane_id in enumerate(lanes.ids)}
    assert lanes.successor_ids[k["1"]] == ("2",)
    assert lanes.roadblock_ids[k["1"]] == lanes.roadblock_ids[k["3"]]  # same-direction neighbours: one roadblock
    assert lanes.is_connector[k["2"]] and not lanes.is_connector[k["1"]]  # interpolating, joins lanes 1 and 4
    assert abs(lanes.speed_limit_mps[k["1"]] - 30 * 0.44704) < 1e-6
    assert log.lights["2"][0] == TrafficLightStatus.GREEN and log.lights["2"][-1] == TrafficLightStatus.RED
    assert len(log.map.crosswalks) == 1
    gap = log.tracks.track_tokens.index("8")
    assert not log.tracks.observed[35, gap] and np.allclose(log.tracks.pose[35, gap], log.tracks.pose[29, gap])
    scenarios, skipped = scenarios_of_log(log)
    assert len(scenarios) == 1 and not skipped
    scenario = scenarios[0]
    assert scenario.token == "waymo/sd_waymo_test/7/30"
    assert scenario.route_roadblock_ids[0] == lanes.roadblock_ids[k["1"]]
    assert lanes.roadblock_ids[k["2"]] in scenario.route_roadblock_ids


def test_a_connector_that_ends_nowhere_is_a_lane(tmp_path):
    data = load_pickle(_waymo_like(tmp_path))
    del data["map_features"]["4"]
    data["map_features"]["2"]["exit_lanes"] = []
    (tmp_path / "deadend.pkl").write_bytes(pickle.dumps(data))
    log = import_log(str(tmp_path / "deadend.pkl"))
    assert not log.map.lanes.is_connector[log.map.lanes.ids.index("2")]
    assert any("kept as lanes" in note for note in log.notes)


def test_scene_without_lanes_and_ego_leaving_the_map(tmp_path):
    path = _waymo_like(tmp_path)
    data = load_pickle(path)
    data["map_features"] = {"9": data["map_features"]["9"]}
    (tmp_path / "nolanes.pkl").write_bytes(pickle.dumps(data))
    with pytest.raises(LogImportError, match="no lanes"):
        import_log(str(tmp_path / "nolanes.pkl"))
    data = load_pickle(path)
    data["tracks"]["7"]["state"]["position"][:, 1] = np.linspace(0.0, 40.0, 91)  # drives off sideways
    (tmp_path / "offmap.pkl").write_bytes(pickle.dumps(data))
    scenarios, skipped = scenarios_of_log(import_log(str(tmp_path / "offmap.pkl")))
    assert not scenarios and len(skipped) == 1
    assert "leaves the map" in skipped[0].reason or "no lane" in skipped[0].reason


def test_database_folder_is_read_through_its_mapping(tmp_path):
    sub = tmp_path / "db" / "part_0"
    sub.mkdir(parents=True)
    shutil.copy(NUSCENES, sub / "scene.pkl")
    (tmp_path / "db" / "dataset_summary.pkl").write_bytes(pickle.dumps({"scene.pkl": {}}))
    (tmp_path / "db" / "dataset_mapping.pkl").write_bytes(pickle.dumps({"scene.pkl": "part_0"}))
    assert find_log_files([str(tmp_path / "db")]) == [str(sub / "scene.pkl")]


def test_hold_unobserved_fills_from_the_nearest_earlier_observation():
    observed = np.array([[False, True], [True, False], [False, False], [True, True]])
    values = np.arange(8.0).reshape(4, 2, 1)
    held = hold_unobserved(values, observed)[..., 0]
    assert held[:, 0].tolist() == [2.0, 2.0, 2.0, 6.0] and held[:, 1].tolist() == [1.0, 1.0, 1.0, 7.0]


def test_window_lengths_follow_the_log():
    scenarios, _ = log_scenarios(NUSCENES)
    assert len(scenarios) == 1
    scenario = scenarios[0]
    log = import_log(NUSCENES)
    assert scenario.start_step == 30 and scenario.duration_steps == log.steps - 1 - 30 - 80  # 3 s past, 8 s future
    assert len(scenario.time_s) == scenario.end_step + 80 + 1
    assert scenario.scenario_type == "nuscenes"
    assert scenario.token.startswith("nuscenes/sd_nuscenes_v1.0-mini_scene-0757_trimmed/ego/")
    assert set(scenario.replayed_agents) <= set(range(len(scenario.agents)))
    many, _ = scenarios_of_log(import_log(NUSCENES), WindowConfig(egos_per_log=3))
    assert many[0].token == scenario.token and len({s.token for s in many}) == len(many)


@pytest.mark.parametrize("challenge", CHALLENGES)
def test_expert_replay_drives_real_logs_as_the_expert(challenge):
    for path in (NUSCENES, NGSIM_2020A):
        scenario = log_scenarios(path)[0][0]
        result = evaluate(run(scenario, ExpertReplay(), challenge))
        assert result.planner_failures == 0
        if challenge == "open_loop_boxes":
            assert result.score > 0.99
        else:
            assert result.metrics["drivable_area_compliance"] == 1.0
            assert result.metrics["no_ego_at_fault_collisions"] == 1.0
            assert result.metrics["ego_progress_along_expert_route"] > 0.95


def test_te_planner_runs_a_real_log_in_every_challenge_without_a_failed_step():
    from nuplan_te_planner.planner import SHIPPED_CHECKPOINT_OPTIONS
    from nuplan_te_planner.runner.suite import PlannerSpec

    planner = PlannerSpec("te_planner", **SHIPPED_CHECKPOINT_OPTIONS).build()
    scenario = log_scenarios(NGSIM_2018A)[0][0]
    for challenge in CHALLENGES:
        history = run(scenario, planner, challenge)
        assert history.planner_failures == 0
        assert all(np.isfinite(t.pose).all() for _, t in history.planned)
        assert np.isfinite(history.ego.pose).all()


def test_the_route_follows_connected_lanes_where_lanes_overlap():
    from nuplan_te_planner.reallogs.lane_graph import LaneRecord, build_map, match_lanes

    line = lambda x0, x1, y: np.stack([np.linspace(x0, x1, 11), np.full(11, y)], 1)  # noqa: E731
    records = [
        LaneRecord("a", line(0, 50, 0.0), successors=("b",), predecessors=(), neighbors=()),
        LaneRecord("b", line(50, 100, 0.0), successors=(), predecessors=("a",), neighbors=()),
        # an unconnected lane lying over b, nearer to the driven path there (as junction lanes overlap in nuScenes)
        LaneRecord("c", line(50, 100, 0.5), successors=(), predecessors=(), neighbors=()),
    ]
    scenario_map, _ = build_map(records)
    driven = np.stack([np.linspace(1, 99, 50), np.full(50, 0.35), np.zeros(50)], 1)
    ids = [scenario_map.lanes.ids[k] for k in match_lanes(scenario_map, driven)]
    assert ids == ["a", "b"]
