"""Training samples: a scene's model inputs plus the logged futures the model learns to predict.

A sample is what GameFormer-Planner's ``data_process.py`` writes per scenario frame, with the same keys, so a
directory of our ``.npz`` files is a GameFormer-Planner training set and the other way round:

==========================  ==================  ===========================================================
key                         shape               content
==========================  ==================  ===========================================================
``ego_agent_past``          ``(21, 7)``         model input (see :mod:`nuplan_te_planner.features`)
``neighbor_agents_past``    ``(20, 21, 11)``    model input
``lanes``                   ``(40, 50, 7)``     model input ``map_lanes``
``crosswalks``              ``(5, 30, 3)``      model input ``map_crosswalks``
``route_lanes``             ``(10, 50, 3)``     model input
``ego_agent_future``        ``(80, 3)``         rear axle x [m], y [m], heading [rad] at t = 0.1 .. 8 s, ego frame
``neighbor_agents_future``  ``(20, 80, 3)``     box centre x, y, heading of neighbour row ``i`` of the past, ego frame;
                                                all zero where that agent is not observed at that step
==========================  ==================  ===========================================================

"Ego frame" is the frame of the current rear-axle pose (x forward, y left), the frame of every model input.
"""

from __future__ import annotations

import glob
import os
from dataclasses import dataclass
from typing import Dict, Iterable, List, Mapping, Optional, Sequence

import numpy as np
import torch

from nuplan_te_planner.angles import wrap_angle
from nuplan_te_planner.features import INPUT_NAMES, FeatureBuilder, GameFormerFeatures
from nuplan_te_planner.features.gameformer import to_ego_frame
from nuplan_te_planner.scenarios.scenario import Scenario

#: Future horizon of the targets: 80 steps of 0.1 s (the model's heads).
TARGET_STEPS = 80
#: Model input name -> the key GameFormer-Planner's processed data uses.
FILE_KEY_OF_INPUT = {
    "ego_agent_past": "ego_agent_past",
    "neighbor_agents_past": "neighbor_agents_past",
    "map_lanes": "lanes",
    "map_crosswalks": "crosswalks",
    "route_lanes": "route_lanes",
}
TARGET_KEYS = ("ego_agent_future", "neighbor_agents_future")
FILE_KEYS = tuple(FILE_KEY_OF_INPUT.values()) + TARGET_KEYS


@dataclass(frozen=True)
class TrainingSample:
    """One frame: ``arrays`` holds the five model inputs (keyed by :data:`INPUT_NAMES`) and the two targets."""

    name: str
    arrays: Dict[str, np.ndarray]


def future_targets(
    features: GameFormerFeatures,
    anchor_pose: np.ndarray,
    ego_future_pose: np.ndarray,
    agent_tokens: Sequence[str],
    agent_future_pose: np.ndarray,
    agent_future_observed: np.ndarray,
) -> Dict[str, np.ndarray]:
    """The targets of one frame in the ego frame of ``anchor_pose``.

    :param features: the frame's inputs; row ``i`` of its neighbours is track ``features.neighbor_tokens[i]``.
    :param anchor_pose: ``(3,)`` current rear-axle x, y, heading, global frame.
    :param ego_future_pose: ``(80, 3)`` rear-axle poses at t = 0.1 .. 8 s, global frame.
    :param agent_tokens: ``A`` track tokens of the columns below (any order, any superset of the neighbours).
    :param agent_future_pose: ``(80, A, 3)`` box-centre poses, global frame (anything where not observed).
    :param agent_future_observed: ``(80, A)`` bool.
    :return: ``ego_agent_future (80, 3)`` and ``neighbor_agents_future (20, 80, 3)``, float32.
    :raises ValueError: on a future shorter than 80 steps or mismatched shapes (the caller picked a frame too close to
        the end of its log).
    """
    ego_future_pose = np.asarray(ego_future_pose, dtype=np.float64)
    agent_future_pose = np.asarray(agent_future_pose, dtype=np.float64)
    agent_future_observed = np.asarray(agent_future_observed, dtype=bool)
    if ego_future_pose.shape != (TARGET_STEPS, 3):
        raise ValueError(f"ego_future_pose must be ({TARGET_STEPS}, 3), got {ego_future_pose.shape}")
    a = len(agent_tokens)
    if agent_future_pose.shape != (TARGET_STEPS, a, 3) or agent_future_observed.shape != (TARGET_STEPS, a):
        raise ValueError(
            f"agent futures must be ({TARGET_STEPS}, {a}, 3) and ({TARGET_STEPS}, {a}), got "
            f"{agent_future_pose.shape} and {agent_future_observed.shape}"
        )
    ego = np.zeros((TARGET_STEPS, 3), dtype=np.float32)
    ego[:, :2] = to_ego_frame(ego_future_pose[:, :2], anchor_pose)
    ego[:, 2] = wrap_angle(ego_future_pose[:, 2] - anchor_pose[2])

    rows = len(features.neighbor_index)
    neighbors = np.zeros((rows, TARGET_STEPS, 3), dtype=np.float32)
    column_of = {token: i for i, token in enumerate(agent_tokens)}
    filled = [(row, column_of[token]) for row, token in enumerate(features.neighbor_tokens) if token in column_of]
    if filled:
        row_index, column = (np.array(v, dtype=np.int64) for v in zip(*filled))
        pose = agent_future_pose[:, column]  # (80, R, 3)
        seen = agent_future_observed[:, column] & np.isfinite(pose).all(-1)
        local = np.zeros((TARGET_STEPS, len(column), 3))
        local[..., :2] = to_ego_frame(np.nan_to_num(pose[..., :2]), anchor_pose)
        local[..., 2] = wrap_angle(np.nan_to_num(pose[..., 2]) - anchor_pose[2])
        local[~seen] = 0.0
        neighbors[row_index] = local.transpose(1, 0, 2)
    return {"ego_agent_future": ego, "neighbor_agents_future": neighbors}


def make_sample(
    name: str,
    features: GameFormerFeatures,
    targets: Mapping[str, np.ndarray],
) -> TrainingSample:
    arrays = {k: features.arrays[k] for k in INPUT_NAMES}
    arrays.update({k: np.asarray(targets[k], dtype=np.float32) for k in TARGET_KEYS})
    return TrainingSample(name, arrays)


def synth14_samples(
    scenario: Scenario, steps: Iterable[int], builder: Optional[FeatureBuilder] = None
) -> List[TrainingSample]:
    """Samples of a Synth14 :class:`~nuplan_te_planner.scenarios.scenario.Scenario` at the given log steps.

    Each step needs 2 s of logged past and 8 s of logged future (:func:`synth14_sample_steps` lists the valid ones).
    """
    builder = builder or FeatureBuilder()
    ego, agents = scenario.ego, scenario.agents
    out = []
    for step in steps:
        end = step + 1 + TARGET_STEPS
        if step < 20 or end > len(scenario.time_s):
            raise ValueError(f"step {step} of {scenario.token} lacks 2 s of past or 8 s of future in its log")
        scene = scenario.scene(step)
        features = builder.build(scene)
        targets = future_targets(
            features,
            scene.ego.current_pose,
            ego.pose[step + 1 : end],
            agents.track_tokens,
            agents.pose[step + 1 : end],
            agents.observed[step + 1 : end],
        )
        out.append(make_sample(f"{scenario.token}_{step:04d}", features, targets))
    return out


def synth14_sample_steps(scenario: Scenario, stride: int = 5) -> List[int]:
    """Every ``stride``-th log step with 2 s of past and 8 s of future logged."""
    return list(range(20, len(scenario.time_s) - TARGET_STEPS, stride))


# ------------------------------------------------------------------------------------------------ storage
def write_samples(samples: Iterable[TrainingSample], directory: str) -> List[str]:
    """One compressed ``<name>.npz`` per sample with GameFormer-Planner's keys; returns the paths."""
    os.makedirs(directory, exist_ok=True)
    paths = []
    for sample in samples:
        path = os.path.join(directory, f"{sample.name}.npz")
        arrays = {FILE_KEY_OF_INPUT.get(k, k): v for k, v in sample.arrays.items()}
        np.savez_compressed(path, **arrays)
        paths.append(path)
    return paths


class SampleSet(torch.utils.data.Dataset):
    """A directory of sample files held in memory as stacked float32 tensors (about 90 kB per sample).

    ``set[i]`` is a dict of the five model inputs (keyed by :data:`INPUT_NAMES`) and the two targets.
    """

    def __init__(self, arrays: Dict[str, torch.Tensor], names: Sequence[str]) -> None:
        lengths = {len(v) for v in arrays.values()}
        if len(lengths) != 1:
            raise ValueError(f"all arrays need the same number of samples, got {sorted(lengths)}")
        self.arrays = arrays
        self.names = list(names)

    @classmethod
    def from_directory(cls, directory: str, neighbors: Optional[int] = None) -> SampleSet:
        """Load every ``*.npz`` of ``directory`` (sorted by name).

        :param neighbors: keep only the first rows of ``neighbor_agents_future`` (GameFormer trains on the first 10).
        :raises FileNotFoundError: when the directory holds no sample; ``KeyError`` when a file lacks a key.
        """
        paths = sorted(glob.glob(os.path.join(directory, "*.npz")))
        if not paths:
            raise FileNotFoundError(f"no training samples (*.npz) in {directory!r}")
        columns: Dict[str, List[np.ndarray]] = {k: [] for k in (*INPUT_NAMES, *TARGET_KEYS)}
        key_of = {**FILE_KEY_OF_INPUT, **{k: k for k in TARGET_KEYS}}
        for path in paths:
            with np.load(path) as data:
                missing = [key_of[k] for k in columns if key_of[k] not in data]
                if missing:
                    raise KeyError(f"{path} lacks {missing}")
                for k in columns:
                    columns[k].append(np.asarray(data[key_of[k]], dtype=np.float32))
        arrays = {k: torch.from_numpy(np.stack(v)) for k, v in columns.items()}
        if neighbors is not None:
            arrays["neighbor_agents_future"] = arrays["neighbor_agents_future"][:, :neighbors]
        return cls(arrays, [os.path.splitext(os.path.basename(p))[0] for p in paths])

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, index: int) -> Dict[str, torch.Tensor]:
        return {k: v[index] for k, v in self.arrays.items()}
