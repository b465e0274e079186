"""nuPlan scenarios -> training samples (GameFormer-Planner's processed-data layout) for ``te-planner train``.

For an ``AbstractScenario`` (a nuPlan database scenario, or a Synth14 one) and an iteration, the inputs are built the
way the planner builds them in simulation: a history buffer of 2 s at 0.1 s (``get_ego_past_trajectory`` /
``get_past_tracked_objects`` plus the current state) goes through :class:`~.scene_builder.SceneBuilder` and the
feature builder; the targets are ``get_ego_future_trajectory`` / ``get_future_tracked_objects`` over 8 s at 0.1 s,
matched to the neighbour rows by track token.

A scenario too short for 8 s of future raises ``ValueError`` from :func:`scenario_samples`; :func:`export_scenarios`
logs it and goes on with the next scenario, and says how many it skipped; it spreads the scenarios over a nuPlan
worker pool and skips sample files already written. :func:`scenarios_from_config` gets the scenarios and the worker
the way ``run_simulation`` does, from nuPlan's Hydra groups (``scenario_builder=nuplan``, a ``scenario_filter``,
``worker=ray_distributed`` / ``single_machine_thread_pool`` / ``sequential``), so ``te-planner nuplan-dataset``
exports any nuPlan split on any of nuPlan's workers.
"""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, List, Optional, Sequence, Tuple

import numpy as np

from nuplan_te_planner.devkit import require_devkit

require_devkit()

from nuplan.planning.scenario_builder.abstract_scenario import AbstractScenario  # noqa: E402
from nuplan.planning.simulation.history.simulation_history_buffer import SimulationHistoryBuffer  # noqa: E402
from nuplan.planning.utils.multithreading.worker_pool import WorkerPool  # noqa: E402
from nuplan.planning.utils.multithreading.worker_utils import worker_map  # noqa: E402

from nuplan_te_planner.devkit.scene_builder import SceneBuilder  # noqa: E402
from nuplan_te_planner.devkit.simulation import search_path_override  # noqa: E402
from nuplan_te_planner.features import FeatureBuilder  # noqa: E402
from nuplan_te_planner.training.samples import (  # noqa: E402
    TARGET_STEPS,
    TrainingSample,
    future_targets,
    make_sample,
    write_samples,
)

logger = logging.getLogger(__name__)

PAST_HORIZON_S = 2.0
PAST_SAMPLES = 20
FUTURE_HORIZON_S = 8.0


def scenario_samples(
    scenario: AbstractScenario,
    iterations: Iterable[int],
    scene_builder: Optional[SceneBuilder] = None,
    feature_builder: Optional[FeatureBuilder] = None,
) -> List[TrainingSample]:
    """Samples of ``scenario`` at the given iterations (named ``<log>_<token>_<iteration>``).

    :raises ValueError: when an iteration lacks 8 s of future (or the scenario's 2 s of past).
    """
    scene_builder = scene_builder or SceneBuilder(scenario.map_api, scenario.get_route_roadblock_ids())
    feature_builder = feature_builder or FeatureBuilder()
    out = []
    for iteration in iterations:
        ego_states = [*scenario.get_ego_past_trajectory(iteration, PAST_HORIZON_S, PAST_SAMPLES)]
        ego_states.append(scenario.get_ego_state_at_iteration(iteration))
        observations = [*scenario.get_past_tracked_objects(iteration, PAST_HORIZON_S, PAST_SAMPLES)]
        observations.append(scenario.get_tracked_objects_at_iteration(iteration))
        history = SimulationHistoryBuffer.initialize_from_list(len(ego_states), ego_states, observations)
        lights = list(scenario.get_traffic_light_status_at_iteration(iteration))
        scene = scene_builder.build(history, lights, iteration)
        features = feature_builder.build(scene)

        ego_future = [*scenario.get_ego_future_trajectory(iteration, FUTURE_HORIZON_S, TARGET_STEPS)]
        detections = [*scenario.get_future_tracked_objects(iteration, FUTURE_HORIZON_S, TARGET_STEPS)]
        if len(ego_future) != TARGET_STEPS or len(detections) != TARGET_STEPS:
            raise ValueError(
                f"{scenario.token} iteration {iteration}: {len(ego_future)} ego / {len(detections)} agent future "
                f"states, {TARGET_STEPS} needed"
            )
        ego_pose = np.array([[s.rear_axle.x, s.rear_axle.y, s.rear_axle.heading] for s in ego_future])
        future = scene_builder.agents_history(detections)
        targets = future_targets(
            features, scene.ego.current_pose, ego_pose, future.track_tokens, future.pose, future.observed
        )
        out.append(make_sample(f"{scenario.log_name}_{scenario.token}_{iteration:04d}", features, targets))
    return out


@dataclass(frozen=True)
class ExportSummary:
    samples: int  # sample files written
    scenarios: int
    skipped: Sequence[str]  # scenarios that could not give samples (too little future logged)
    existing: int = 0  # sample files that were there already (not written again)


def sample_name(scenario: AbstractScenario, iteration: int) -> str:
    """The sample file name (without ``.npz``) of ``scenario`` at ``iteration``."""
    return f"{scenario.log_name}_{scenario.token}_{iteration:04d}"


def _export_one(scenario: AbstractScenario, directory: str, stride: int) -> Tuple[int, int, Optional[str]]:
    """(written, existing, skipped token or None) for one scenario; files already in ``directory`` are kept."""
    iterations = range(0, scenario.get_number_of_iterations(), stride)
    missing = [i for i in iterations if not os.path.isfile(os.path.join(directory, sample_name(scenario, i) + ".npz"))]
    if not missing:
        return 0, len(iterations), None
    try:
        samples = scenario_samples(scenario, missing)
    except ValueError as error:
        logger.warning("skipping scenario %s: %s", scenario.token, error)
        return 0, len(iterations) - len(missing), scenario.token
    return len(write_samples(samples, directory)), len(iterations) - len(missing), None


def _export_chunk(tasks: List[Tuple[AbstractScenario, str, int]]) -> List[Tuple[int, int, Optional[str]]]:
    return [_export_one(*task) for task in tasks]


def export_scenarios(
    scenarios: Sequence[AbstractScenario], directory: str, stride: int = 5, worker: Optional[WorkerPool] = None
) -> ExportSummary:
    """Write every ``stride``-th iteration of each scenario as a sample file; a scenario that cannot give samples
    (too little future logged) is logged and skipped. Files already in ``directory`` are not computed again (a
    stopped export resumes).

    :param worker: a nuPlan ``WorkerPool`` (``Sequential``, ``SingleMachineParallelExecutor``, ``RayDistributed``:
        the ``worker`` Hydra group of ``run_simulation``) to spread the scenarios over; default: this process.
    """
    os.makedirs(directory, exist_ok=True)
    tasks = [(scenario, directory, stride) for scenario in scenarios]
    results = _export_chunk(tasks) if worker is None else worker_map(worker, _export_chunk, tasks)
    skipped = tuple(token for _, _, token in results if token is not None)
    if skipped:
        logger.warning("%d of %d scenarios skipped (see the warnings above)", len(skipped), len(tasks))
    return ExportSummary(sum(r[0] for r in results), len(tasks), skipped, sum(r[1] for r in results))


def scenarios_from_config(
    scenario_builder: str = "nuplan",
    scenario_filter: str = "test14_random",
    output_dir: str = "results/nuplan_dataset",
    overrides: Sequence[str] = (),
) -> Tuple[List[AbstractScenario], WorkerPool]:
    """The scenarios nuPlan's ``run_simulation`` would run for these config groups (this package's ``config/`` and
    nuPlan's own), built by the devkit's scenario builder and filter, sequentially.

    :param overrides: further Hydra overrides, e.g. ``scenario_builder.data_root=/data/nuplan``, ``worker=...``
        (default ``worker=sequential``).
    :return: the scenarios and the worker pool of the ``worker`` group (to export with).
    """
    import nuplan.planning.script as script
    from hydra import compose, initialize_config_dir
    from nuplan.planning.script.builders.scenario_building_builder import build_scenario_builder
    from nuplan.planning.script.builders.scenario_filter_builder import build_scenario_filter
    from nuplan.planning.script.builders.worker_pool_builder import build_worker

    simulation_configs = Path(script.__file__).resolve().parent / "config" / "simulation"
    with initialize_config_dir(config_dir=str(simulation_configs), version_base=None):
        cfg = compose(
            "default_simulation",
            overrides=[
                search_path_override(),
                f"scenario_builder={scenario_builder}",
                f"scenario_filter={scenario_filter}",
                f"output_dir={output_dir}",
                *([] if any(o.lstrip("+").startswith("worker=") for o in overrides) else ["worker=sequential"]),
                *overrides,
            ],
        )
    worker = build_worker(cfg)
    return build_scenario_builder(cfg).get_scenarios(build_scenario_filter(cfg.scenario_filter), worker), worker
