"""The nuPlan adapter against the real devkit: GeoPackage export, AbstractScenario, PlannerInput -> Scene, the
AbstractPlanner, and the Hydra planner configs. Skips where nuplan-devkit (or geopandas / pyogrio, which it needs) is
not installed; tests/test_devkit_simulation.py runs nuPlan's run_simulation end to end."""

from __future__ import annotations

import logging
import math
import os
import pickle
import signal
import threading
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("nuplan", reason="nuplan-devkit is not installed (see README, section nuPlan)")
pytest.importorskip("geopandas", reason="geopandas (a nuplan-devkit dependency) is not installed")

from hydra.utils import instantiate  # noqa: E402
from nuplan.common.actor_state.state_representation import Point2D  # noqa: E402
from nuplan.common.maps.maps_datatypes import SemanticMapLayer  # noqa: E402
from nuplan.planning.simulation.history.simulation_history_buffer import SimulationHistoryBuffer  # noqa: E402
from nuplan.planning.simulation.observation.observation_type import DetectionsTracks, Sensors  # noqa: E402
from nuplan.planning.simulation.planner.abstract_planner import PlannerInitialization, PlannerInput  # noqa: E402
from nuplan.planning.simulation.simulation_time_controller.simulation_iteration import (  # noqa: E402
    SimulationIteration,
)
from omegaconf import OmegaConf  # noqa: E402
from test_configs import CONFIG_DIR, PRESET_THRESHOLDS  # noqa: E402

from nuplan_te_planner.devkit.planner import TEGameFormerPlanner  # noqa: E402
from nuplan_te_planner.devkit.scenario import Synth14Scenario, build_scenario  # noqa: E402
from nuplan_te_planner.features import FeatureBuilder  # noqa: E402
from nuplan_te_planner.model import GameFormer  # noqa: E402
from nuplan_te_planner.planner import PlannerConfig  # noqa: E402
from nuplan_te_planner.step_process import thread_step_process  # noqa: E402

LIGHTS = "starting_straight_traffic_light_intersection_traversal"


#: The returned states are float32 (float32_states, the leaderboard's precision): one float32 step at Synth14's
#: coordinates (up to about 610 m from the map's origin) [m].
FLOAT32_SPACING_M = float(np.spacing(np.float32(1024.0)))

@pytest.fixture(scope="module")
def maps_root(tmp_path_factory) -> str:
    return str(tmp_path_factory.mktemp("synth14_maps"))


@pytest.fixture(scope="module")
def light_scenario(maps_root) -> Synth14Scenario:
    return build_scenario(LIGHTS, 0, maps_root)


def _planner_input(scenario: Synth14Scenario, iteration: int = 0) -> PlannerInput:
    """What nuPlan's Simulation hands the planner at iteration 0 (2 s buffer + the current state)."""
    history = SimulationHistoryBuffer.initialize_from_scenario(22, scenario, DetectionsTracks)
    history.append(scenario.initial_ego_state, scenario.initial_tracked_objects)
    lights = list(scenario.get_traffic_light_status_at_iteration(iteration))
    return PlannerInput(SimulationIteration(scenario.get_time_point(iteration), iteration), history, lights)


def _initialized(planner: TEGameFormerPlanner, scenario: Synth14Scenario) -> TEGameFormerPlanner:
    planner.initialize(
        PlannerInitialization(scenario.get_route_roadblock_ids(), scenario.get_mission_goal(), scenario.map_api)
    )
    return planner


def _random_planner(**kwargs) -> TEGameFormerPlanner:
    return TEGameFormerPlanner(checkpoint_path="random", config=PlannerConfig(), **kwargs)


# ---------------------------------------------------------------------------------------------- map export
@pytest.mark.parametrize("scenario_type", ["following_lane_with_lead", LIGHTS, "traversing_pickup_dropoff"])
def test_exported_map_serves_lanes_route_and_lights(maps_root, scenario_type):
    scenario = build_scenario(scenario_type, 1, maps_root)
    synth, export, map_api = scenario.synth14, scenario.map_export, scenario.map_api
    # every Synth14 lane is a nuPlan lane (or connector) with its centre line (ends trimmed by at most 1 m)
    for k, lane_id in enumerate(synth.map.lanes.ids):
        fid = str(export.lane_fid[lane_id])
        layer = SemanticMapLayer.LANE_CONNECTOR if synth.map.lanes.is_connector[k] else SemanticMapLayer.LANE
        lane = map_api.get_map_object(fid, layer)
        assert lane is not None, lane_id
        nuplan_line = np.array([[s.x, s.y] for s in lane.baseline_path.discrete_path])
        synth_line = synth.map.lanes.centerlines.element(k)
        assert np.linalg.norm(nuplan_line[-1] - synth_line[-1]) <= 1.01
        assert np.linalg.norm(nuplan_line[0] - synth_line[0]) <= 1.01
    # the route is a chain of roadblocks, each leading into the next, through nuPlan's own graph
    blocks = [
        map_api.get_map_object(r, SemanticMapLayer.ROADBLOCK)
        or map_api.get_map_object(r, SemanticMapLayer.ROADBLOCK_CONNECTOR)
        for r in scenario.get_route_roadblock_ids()
    ]
    assert all(b is not None for b in blocks)
    for block, following in zip(blocks[:-1], blocks[1:]):
        assert following.id in [edge.id for edge in block.outgoing_edges]
    # the ego starts inside the drivable area and on a route lane
    start = scenario.initial_ego_state.rear_axle
    assert map_api.is_in_layer(Point2D(start.x, start.y), SemanticMapLayer.DRIVABLE_AREA)
    # light-controlled connectors carry their stop lines
    for lane_id in synth.map.light_lanes:
        connector = map_api.get_map_object(str(export.lane_fid[lane_id]), SemanticMapLayer.LANE_CONNECTOR)
        assert connector.has_traffic_lights()


# ---------------------------------------------------------------------------------------------- scene builder
def test_scene_from_planner_input_matches_the_native_scene(light_scenario):
    """The devkit path (AbstractScenario -> history buffer -> SceneBuilder) gives the model the same ego and agent
    features as the devkit-free runner's Scene of the same moment, and the same light states."""
    planner = _initialized(_random_planner(), light_scenario)
    planner_input = _planner_input(light_scenario)
    scene = planner._scenes.build(planner_input.history, planner_input.traffic_light_data)
    synth = light_scenario.synth14
    native = synth.scene(synth.start_step)
    np.testing.assert_allclose(scene.ego.pose, native.ego.pose, atol=1e-9)
    np.testing.assert_allclose(scene.ego.time_s, native.ego.time_s, atol=1e-9)
    np.testing.assert_allclose(scene.ego.velocity_body, native.ego.velocity_body, atol=1e-9)
    builder = FeatureBuilder()
    ours, theirs = builder.build(scene), builder.build(native)
    np.testing.assert_allclose(ours.arrays["ego_agent_past"], theirs.arrays["ego_agent_past"], atol=1e-5)
    np.testing.assert_allclose(ours.arrays["neighbor_agents_past"], theirs.arrays["neighbor_agents_past"], atol=1e-4)
    assert ours.neighbor_tokens == theirs.neighbor_tokens
    # light states reach the lanes they belong to
    lane_id_of = light_scenario.map_export.lane_id_of
    native_light = dict(zip(native.map.lanes.ids, native.map.lanes.traffic_light))
    for lane, light in zip(scene.map.lanes.ids, scene.map.lanes.traffic_light):
        if lane_id_of.get(lane) in native_light:
            assert light == native_light[lane_id_of[lane]], lane
    assert scene.map.lanes.on_route.any() and len(scene.map.drivable_area) > 0


def test_short_history_buffer_still_gives_a_21_step_scene(light_scenario):
    planner = _initialized(_random_planner(), light_scenario)
    history = SimulationHistoryBuffer.initialize_from_list(
        3, [light_scenario.initial_ego_state], [light_scenario.initial_tracked_objects], 0.1
    )
    scene = planner._scenes.build(history, [])
    assert len(scene.ego.time_s) == 21 and np.all(np.diff(scene.ego.time_s) > 0)
    np.testing.assert_allclose(scene.ego.pose, np.repeat(scene.ego.pose[-1:], 21, axis=0))


# ---------------------------------------------------------------------------------------------- planner
def test_planner_returns_an_8_s_trajectory_from_now(light_scenario):
    planner = _initialized(_random_planner(thresholds=(30.0, 28.0)), light_scenario)
    planner_input = _planner_input(light_scenario)
    trajectory = planner.compute_trajectory(planner_input)
    states = trajectory.get_sampled_trajectory()
    now = light_scenario.get_time_point(0)
    assert states[0].time_point.time_us == now.time_us
    assert trajectory.end_time.time_s - now.time_s >= 8.0 - 1e-9
    poses = np.array([[s.rear_axle.x, s.rear_axle.y, s.rear_axle.heading] for s in states])
    assert np.isfinite(poses).all()
    start = light_scenario.initial_ego_state.rear_axle
    np.testing.assert_allclose(poses[0], [start.x, start.y, start.heading], atol=1e-6 + FLOAT32_SPACING_M)
    report = planner.last_report
    assert report is not None and report.agent_decodes > 0
    assert planner.name() == "te_gameformer" and planner.observation_type() is DetectionsTracks


def test_planner_thresholds_reach_the_model_and_change_at_run_time(light_scenario):
    planner = _initialized(_random_planner(thresholds=(40.0, 30.0)), light_scenario)
    assert planner._planner.model.gate.config.thresholds == (40.0, 30.0)
    planner.set_thresholds(None)
    assert planner._planner.model.gate.config.thresholds is None


def test_an_unreadable_observation_gives_a_logged_stop_not_a_crash(light_scenario, caplog):
    planner = _initialized(_random_planner(), light_scenario)
    ego = light_scenario.initial_ego_state
    history = SimulationHistoryBuffer.initialize_from_list(3, [ego], [Sensors(pointcloud=None, images=None)], 0.1)
    planner_input = PlannerInput(SimulationIteration(ego.time_point, 0), history, [])
    with caplog.at_level(logging.ERROR, logger="nuplan_te_planner.devkit.planner"):
        trajectory = planner.compute_trajectory(planner_input)
    assert "could not build the scene" in caplog.text
    states = trajectory.get_sampled_trajectory()
    speeds = np.array([s.dynamic_car_state.rear_axle_velocity_2d.x for s in states])
    assert speeds[-1] == 0.0 and np.all(np.diff(speeds) <= 1e-9)
    assert trajectory.end_time.time_s - ego.time_point.time_s >= 8.0 - 1e-9


def test_compute_before_initialize_is_a_clear_error(light_scenario):
    with pytest.raises(RuntimeError, match="initialize"):
        _random_planner().compute_planner_trajectory(_planner_input(light_scenario))


def test_missing_checkpoint_fails_at_initialize_with_its_path(light_scenario, tmp_path):
    planner = TEGameFormerPlanner(checkpoint_path=str(tmp_path / "missing.pth"))
    with pytest.raises(FileNotFoundError, match="missing.pth"):
        _initialized(planner, light_scenario)


# ---------------------------------------------------------------------------------------------- hydra configs
@pytest.mark.parametrize("preset", sorted(PRESET_THRESHOLDS))
def test_planner_configs_instantiate_the_planner(preset, monkeypatch):
    monkeypatch.delenv("TE_GAMEFORMER_CHECKPOINT", raising=False)
    config = OmegaConf.load(CONFIG_DIR / "planner" / f"{preset}.yaml")
    planner = instantiate(config[preset])
    assert isinstance(planner, TEGameFormerPlanner)
    assert planner.name() == preset
    assert planner.config.thresholds == PRESET_THRESHOLDS[preset]
    assert planner.checkpoint_path is None
    assert planner.config.scorer.progress_on_route_only is False  # PDM-Closed's progress by default
    override = OmegaConf.merge(config[preset], {"progress_on_route_only": True})
    assert instantiate(override).config.scorer.progress_on_route_only is True
    assert planner.config.proposals.lane_changes is False  # PDM-Closed's grid by default
    override = OmegaConf.merge(config[preset], {"lane_changes": True})
    assert instantiate(override).config.proposals.lane_changes is True


def test_random_weights_are_reproducible_per_seed(light_scenario):
    a = _initialized(_random_planner(seed=3), light_scenario)._planner.model
    b = _initialized(_random_planner(seed=3), light_scenario)._planner.model
    assert isinstance(a, GameFormer)
    for (name, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        assert np.array_equal(x.numpy(), y.numpy()), name


@pytest.mark.parametrize("entry", ["default_simulation", "default_submission_planner"])
def test_nuplan_entry_points_compose_the_presets(entry, monkeypatch):
    """run_simulation's and the leaderboard's run_submission_planner's configs, with config/ on the search path."""
    import nuplan.planning.script as script
    from hydra import compose, initialize_config_dir
    from nuplan.planning.script.builders.planner_builder import build_planners

    from nuplan_te_planner.devkit.simulation import search_path_override

    monkeypatch.delenv("TE_GAMEFORMER_CHECKPOINT", raising=False)
    config_dir = str(Path(script.__file__).parent / "config" / "simulation")
    overrides = ["planner=te_gameformer_test14_hard_reactive", "output_dir=/tmp/unused", search_path_override()]
    if entry == "default_simulation":
        overrides += ["+simulation=closed_loop_reactive_agents", "scenario_builder=synth14", "scenario_filter=synth14"]
    with initialize_config_dir(config_dir=config_dir, version_base=None):
        cfg = compose(entry, overrides=overrides)
    (planner,) = build_planners(cfg.planner, None)
    assert isinstance(planner, TEGameFormerPlanner)
    assert planner.config.thresholds == (40.0, 30.0)
    if entry == "default_simulation":
        assert cfg.scenario_builder._target_.endswith("Synth14ScenarioBuilder")


# ---------------------------------------------------------------------------------------------- route repair
def test_route_repair_restores_a_route_that_starts_late_and_has_a_gap(light_scenario, caplog):
    route = list(light_scenario.get_route_roadblock_ids())
    start = light_scenario.initial_ego_state.rear_axle
    ego_block = light_scenario.map_api.get_one_map_object(Point2D(start.x, start.y), SemanticMapLayer.ROADBLOCK)
    k = route.index(ego_block.id)  # Synth14's route starts behind the ego
    assert len(route) >= k + 4, route
    broken = route[k + 1 : k + 2] + route[k + 3 :]  # starts after the ego's roadblock and misses one
    planner = _random_planner()
    planner.initialize(PlannerInitialization(broken, light_scenario.get_mission_goal(), light_scenario.map_api))
    with caplog.at_level(logging.INFO, logger="nuplan_te_planner.devkit.route_graph"):
        planner.compute_planner_trajectory(_planner_input(light_scenario))
    repair = planner.route_repair
    assert repair.roadblock_ids == tuple(route[k:])
    assert repair.prepended == (route[k],) and repair.inserted == (route[k + 2],)
    assert "route repaired" in caplog.text
    # the scene marks the ego's lanes as on the route again; without the repair they are off it
    history = _planner_input(light_scenario).history
    lanes = planner._scenes.build(history).map.lanes
    np.testing.assert_array_equal(lanes.on_route, [r in route[k:] for r in lanes.roadblock_ids])
    unrepaired = _random_planner(repair_route=False)
    unrepaired.initialize(PlannerInitialization(broken, light_scenario.get_mission_goal(), light_scenario.map_api))
    unrepaired.compute_planner_trajectory(_planner_input(light_scenario))
    off = unrepaired._scenes.build(history).map.lanes
    ego_lanes = [r == route[k] for r in off.roadblock_ids]
    assert any(ego_lanes) and not off.on_route[ego_lanes].any() and lanes.on_route[ego_lanes].all()


def test_route_repair_can_be_switched_off_and_leaves_a_sound_route_alone(light_scenario):
    route = list(light_scenario.get_route_roadblock_ids())
    planner = _random_planner(repair_route=False)
    planner.initialize(PlannerInitialization(route[3:], light_scenario.get_mission_goal(), light_scenario.map_api))
    planner.compute_planner_trajectory(_planner_input(light_scenario))
    assert planner.route_repair is None and planner._scenes.route_roadblock_ids == tuple(route[3:])
    sound = _initialized(_random_planner(), light_scenario)
    sound.compute_planner_trajectory(_planner_input(light_scenario))
    assert not sound.route_repair.changed and sound.route_repair.unresolved == ()
    assert sound._scenes.route_roadblock_ids == tuple(route)


# ---------------------------------------------------------------------------------------------- bad observations
class _MapWithout:
    """The scenario's map API with some layers missing from every proximity query (or raising for every one)."""

    def __init__(self, map_api, missing=(), raises=False) -> None:
        self._map_api, self._missing, self._raises = map_api, set(missing), raises

    def get_proximal_map_objects(self, point, radius, layers):
        if self._raises:
            raise RuntimeError("map query failed")
        asked = [layer for layer in layers if layer not in self._missing]
        found = self._map_api.get_proximal_map_objects(point, radius, asked)
        return {layer: objects for layer, objects in found.items() if layer not in self._missing}

    def __getattr__(self, name):
        return getattr(self._map_api, name)


def _mutated_tracks(observation, nan_box: bool, duplicate: bool):
    from nuplan.common.actor_state.agent import Agent
    from nuplan.common.actor_state.oriented_box import OrientedBox
    from nuplan.common.actor_state.state_representation import StateSE2
    from nuplan.common.actor_state.tracked_objects import TrackedObjects

    objects = list(observation.tracked_objects.tracked_objects)
    agents = [o for o in objects if isinstance(o, Agent)]
    assert agents, "the scenario has agents to mutate"
    first = agents[0]
    if nan_box:
        box = OrientedBox(StateSE2(math.nan, first.center.y, first.center.heading), first.box.length, math.nan, 1.5)
        objects[objects.index(first)] = Agent(first.tracked_object_type, box, first.velocity, first.metadata)
    if duplicate:  # a second object under the first one's track token, 2 m beside it
        c = first.center
        box = OrientedBox(StateSE2(c.x + 2.0, c.y, c.heading), first.box.length, first.box.width, 1.5)
        objects.append(Agent(first.tracked_object_type, box, first.velocity, first.metadata))
    return DetectionsTracks(TrackedObjects(objects))


@pytest.mark.parametrize(
    "mutation",
    ["nan_box", "duplicate_token", "nan_box_and_duplicate", "no_crosswalks_or_stop_lines", "no_lanes", "map_raises"],
)
def test_mutated_observations_and_map_layers_never_crash_a_step(light_scenario, mutation, caplog):
    planner = _initialized(_random_planner(), light_scenario)
    planner_input = _planner_input(light_scenario)
    history = planner_input.history
    observations = list(history.observations)
    if mutation in ("nan_box", "duplicate_token", "nan_box_and_duplicate"):
        observations = [
            _mutated_tracks(o, nan_box=mutation != "duplicate_token", duplicate=mutation != "nan_box")
            for o in observations
        ]
    else:
        missing = {
            "no_crosswalks_or_stop_lines": [SemanticMapLayer.CROSSWALK, SemanticMapLayer.STOP_LINE],
            "no_lanes": [SemanticMapLayer.LANE, SemanticMapLayer.LANE_CONNECTOR],
            "map_raises": [],
        }[mutation]
        planner._scenes.map_api = _MapWithout(planner._scenes.map_api, missing, raises=mutation == "map_raises")
    buffer = SimulationHistoryBuffer.initialize_from_list(
        len(observations), list(history.ego_states), observations, history.sample_interval
    )
    with caplog.at_level(logging.WARNING, logger="nuplan_te_planner"):
        trajectory = planner.compute_trajectory(
            PlannerInput(planner_input.iteration, buffer, planner_input.traffic_light_data)
        )
    states = trajectory.get_sampled_trajectory()
    poses = np.array([[s.rear_axle.x, s.rear_axle.y, s.rear_axle.heading] for s in states])
    assert np.isfinite(poses).all()
    assert trajectory.end_time.time_s - states[0].time_point.time_s >= 8.0 - 1e-9
    start = light_scenario.initial_ego_state.rear_axle
    np.testing.assert_allclose(poses[0], [start.x, start.y, start.heading], atol=1e-6 + FLOAT32_SPACING_M)
    if mutation == "map_raises":
        assert "could not build the scene" in caplog.text
    else:
        report = planner.last_report
        said = " ".join(report.reasons)
        if "nan" in mutation:
            assert "non-finite" in said
        if mutation == "duplicate_token":  # the copy is ignored: the step is the unmutated one's
            reference = _initialized(_random_planner(), light_scenario)
            expected = reference.compute_trajectory(planner_input).get_sampled_trajectory()
            assert report.decision == reference.last_report.decision
            np.testing.assert_array_equal(
                poses, [[s.rear_axle.x, s.rear_axle.y, s.rear_axle.heading] for s in expected]
            )
            assert "repeat an earlier track token" in caplog.text
        if mutation == "no_lanes":
            assert "no route lane" in said or "no drivable area" in said


def test_the_proximity_index_returns_what_nuplans_map_query_returns(light_scenario):
    """Same objects, same order, for points on and off the map and every layer the scene builder asks for."""
    from nuplan.common.actor_state.state_representation import Point2D

    from nuplan_te_planner.devkit.scene_builder import ProximityIndex

    map_api = light_scenario.map_api
    index = ProximityIndex(map_api)
    layers = [
        SemanticMapLayer.LANE,
        SemanticMapLayer.LANE_CONNECTOR,
        SemanticMapLayer.CROSSWALK,
        SemanticMapLayer.ROADBLOCK,
        SemanticMapLayer.ROADBLOCK_CONNECTOR,
        SemanticMapLayer.CARPARK_AREA,
        SemanticMapLayer.STOP_LINE,
    ]
    ego = light_scenario.initial_ego_state.rear_axle
    compared = 0
    for dx, dy, radius in ((0, 0, 60.0), (0, 0, 110.0), (35.0, -20.0, 60.0), (0, 0, 5.0), (5000.0, 0, 60.0)):
        point = Point2D(ego.x + dx, ego.y + dy)
        theirs = map_api.get_proximal_map_objects(point, radius, layers)
        ours = index.query(point, radius, layers)
        for layer in layers:
            assert [o.id for o in ours[layer]] == [o.id for o in theirs[layer]], (layer, dx, dy, radius)
            compared += len(theirs[layer])
    assert compared > 50  # the comparison saw real objects, not only empty patches


def _drivable_union(rings, box):
    import shapely

    polygons = [shapely.Polygon(rings.element(i)).buffer(0) for i in range(len(rings))]
    return shapely.intersection(shapely.union_all(polygons), box)


def test_the_scene_s_drivable_area_is_nuplans_drivable_area(maps_root):
    """The scorer's drivable area in nuPlan covers what nuPlan's DRIVABLE_AREA covers (road segments with their
    shoulders, intersections, car parks), which is the native scene's: a right turn that cuts the junction's corner
    stays on it (roadblocks and roadblock connectors alone leave out 544 m^2 of corners and shoulders here)."""
    import shapely

    scenario = build_scenario("starting_right_turn", 0, maps_root)
    planner = _initialized(_random_planner(), scenario)
    planner_input = _planner_input(scenario)
    scene = planner._scenes.build(planner_input.history, planner_input.traffic_light_data)
    native = scenario.synth14.scene(scenario.synth14.start_step)
    x, y = native.ego.current_pose[:2]
    box = shapely.box(x - 50.0, y - 50.0, x + 50.0, y + 50.0)
    theirs, ours = _drivable_union(native.map.drivable_area, box), _drivable_union(scene.map.drivable_area, box)
    assert theirs.area > 1000.0
    assert theirs.difference(ours).area < 0.5 and ours.difference(theirs).area < 0.5


def test_scenes_built_step_by_step_equal_scenes_built_afresh(light_scenario):
    """The scene builder reads each observation once and reuses it while the buffer rolls on: the agents it gives at
    every step are those a new builder (nothing cached) reads from the same buffer."""
    from nuplan_te_planner.devkit.scene_builder import SceneBuilder

    planner = _initialized(_random_planner(), light_scenario)
    planner_input = _planner_input(light_scenario)
    history = planner_input.history
    rolling = planner._scenes
    route = rolling.route_roadblock_ids
    for iteration in range(1, 6):
        history.append(
            light_scenario.get_ego_state_at_iteration(iteration),
            light_scenario.get_tracked_objects_at_iteration(iteration),
        )
        ours = rolling.build(history, planner_input.traffic_light_data, iteration)
        fresh = SceneBuilder(light_scenario.map_api, route).build(history, planner_input.traffic_light_data, iteration)
        assert ours.agents.track_tokens == fresh.agents.track_tokens and len(ours.agents) > 0
        np.testing.assert_array_equal(ours.agents.observed, fresh.agents.observed)
        for name in ("pose", "velocity", "size"):
            np.testing.assert_array_equal(getattr(ours.agents, name), getattr(fresh.agents, name))
    assert 0 < len(rolling._observations) <= 64


# ---------------------------------------------------------------------------------------------- step process
def _states(trajectory) -> np.ndarray:
    return np.array(
        [
            [s.time_point.time_us, s.rear_axle.x, s.rear_axle.y, s.rear_axle.heading, s.dynamic_car_state.speed]
            for s in trajectory.get_sampled_trajectory()
        ]
    )


def test_off_the_main_thread_the_step_runs_in_a_child_process_with_the_same_trajectory(light_scenario):
    """step_process=auto: a thread-pool worker's planner steps in a process of its own, and drives as in-process."""
    planner_input = _planner_input(light_scenario)
    in_process = _initialized(_random_planner(step_process="never", torch_threads=1), light_scenario)
    expected = _states(in_process.compute_trajectory(planner_input))
    assert in_process._spec is None and in_process._planner is not None

    got = {}

    def worker():
        planner = _initialized(_random_planner(torch_threads=1), light_scenario)
        got["states"] = _states(planner.compute_trajectory(planner_input))
        got["planner"] = planner

    thread = threading.Thread(target=worker)
    thread.start()
    thread.join()
    threaded = got["planner"]
    assert threaded._spec is not None and threaded._planner is None
    # nuPlan pickles the planner into every simulation log: the copy holds no pipe and finds a step process again
    copy = pickle.loads(pickle.dumps(threaded))
    assert copy._child is None
    np.testing.assert_array_equal(_states(copy.compute_trajectory(planner_input)), expected)
    np.testing.assert_array_equal(got["states"], expected)
    assert threaded.last_report.agent_decodes == in_process.last_report.agent_decodes


def test_a_dead_step_process_gives_a_logged_stop_and_the_next_step_a_new_one(light_scenario, caplog):
    planner = _initialized(_random_planner(step_process="always", torch_threads=1), light_scenario)
    planner_input = _planner_input(light_scenario)
    planner.compute_trajectory(planner_input)
    child = thread_step_process(planner._spec)
    assert planner._child is child
    os.kill(child.pid, signal.SIGKILL)
    with caplog.at_level(logging.ERROR, logger="nuplan_te_planner.devkit.planner"):
        stop = planner.compute_trajectory(planner_input)
    assert "step process died" in caplog.text
    speeds = _states(stop)[:, 4]
    assert speeds[-1] == 0.0 and np.all(np.diff(speeds) <= 1e-9)
    planner.last_report = None
    planner.compute_trajectory(planner_input)
    assert planner.last_report is not None and planner.last_report.agent_decodes > 0
    assert thread_step_process(planner._spec).pid != child.pid
    thread_step_process(planner._spec).close()


def test_an_unknown_step_process_mode_is_a_clear_error():
    with pytest.raises(ValueError, match="step_process"):
        _random_planner(step_process="sometimes")
