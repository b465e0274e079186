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
``ego_agent_future_valid``  ``(80,)``           1 where the ego's future is logged, 0 past the log's end (its rows
                                                are zero there); optional: a file without it (GameFormer-Planner's,
                                                Synth14's) has the whole future
==========================  ==================  ===========================================================

The last key is this project's addition: recorded logs end, and an ego's future that the log does not hold is masked
in the loss and the metrics, never invented. GameFormer-Planner's own loader reads the other keys and ignores it.

"Ego frame" is the frame of the current rear-axle pose (x forward, y left), the frame of every model input.
"""

from __future__ import annotations

import glob
import os
from dataclasses import dataclass
from typing import Dict, Iterable, Iterator, List, Mapping, Optional, Sequence, Tuple

import numpy as np
import torch
from tqdm import tqdm

from nuplan_te_planner.angles import wrap_angle
from nuplan_te_planner.features import INPUT_NAMES, FeatureBuilder, GameFormerFeatures
from nuplan_te_planner.features.gameformer import to_ego_frame
from nuplan_te_planner.features.layout import EgoFeature, LaneFeature, NeighborFeature, PolylineFeature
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
#: The ego future's validity (80,): optional in a file (missing = all logged), always in a sample read.
EGO_VALID_KEY = "ego_agent_future_valid"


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
    ego_future_observed: Optional[np.ndarray] = None,
) -> Dict[str, np.ndarray]:
    """The targets of one frame in the ego frame of ``anchor_pose``.

    :param features: the frame's inputs; row ``i`` of its neighbours is track ``features.neighbor_tokens[i]``.
    :param anchor_pose: ``(3,)`` current rear-axle x, y, heading, global frame.
    :param ego_future_pose: ``(80, 3)`` rear-axle poses at t = 0.1 .. 8 s, global frame.
    :param agent_tokens: ``A`` track tokens of the columns below (any order, any superset of the neighbours).
    :param agent_future_pose: ``(80, A, 3)`` box-centre poses, global frame (anything where not observed).
    :param agent_future_observed: ``(80, A)`` bool.
    :param ego_future_observed: ``(80,)`` bool, where ``ego_future_pose`` is logged (default: everywhere); the rows
        past it are zero in the target and 0 in its ``ego_agent_future_valid``.
    :return: ``ego_agent_future (80, 3)``, ``neighbor_agents_future (20, 80, 3)`` and ``ego_agent_future_valid
        (80,)``, float32.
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
    ego_valid = np.ones(TARGET_STEPS, dtype=bool)
    if ego_future_observed is not None:
        ego_valid = np.asarray(ego_future_observed, dtype=bool).reshape(TARGET_STEPS)
    ego_valid = ego_valid & np.isfinite(ego_future_pose).all(-1)
    ego = np.zeros((TARGET_STEPS, 3), dtype=np.float32)
    ego[:, :2] = to_ego_frame(np.nan_to_num(ego_future_pose[:, :2]), anchor_pose)
    ego[:, 2] = wrap_angle(np.nan_to_num(ego_future_pose[:, 2]) - anchor_pose[2])
    ego[~ego_valid] = 0.0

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
    return {"ego_agent_future": ego, "neighbor_agents_future": neighbors, EGO_VALID_KEY: ego_valid.astype(np.float32)}


def make_sample(
    name: str,
    features: GameFormerFeatures,
    targets: Mapping[str, np.ndarray],
) -> TrainingSample:
    arrays = {k: features.arrays[k] for k in INPUT_NAMES}
    arrays.update({k: np.asarray(targets[k], dtype=np.float32) for k in TARGET_KEYS})
    valid = targets.get(EGO_VALID_KEY)
    arrays[EGO_VALID_KEY] = np.ones(TARGET_STEPS, np.float32) if valid is None else np.asarray(valid, np.float32)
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
    return _sample_steps(len(scenario.time_s), stride)


def _sample_steps(log_states: int, stride: int) -> List[int]:
    return list(range(20, log_states - TARGET_STEPS, stride))


@dataclass(frozen=True)
class ExportCount:
    """What an export did: sample files written, and files that were there already (not written again)."""

    written: int
    existing: int


def _export_scenario(task: Tuple[str, int, int, str]) -> ExportCount:
    from nuplan_te_planner.scenarios.families import generate
    from nuplan_te_planner.scenarios.scenario import LOG_STATES

    name, seed, stride, directory = task
    # Every Synth14 log has LOG_STATES states and the token "<type>_<seed>": when all of its sample files are there,
    # the scenario is not generated again (a resumed export skips what it wrote at file-check speed).
    expected = _sample_steps(LOG_STATES, stride)
    if all(os.path.isfile(os.path.join(directory, f"{name}_{seed}_{s:04d}.npz")) for s in expected):
        return ExportCount(0, len(expected))
    scenario = generate(name, seed)
    steps = synth14_sample_steps(scenario, stride)
    missing = [s for s in steps if not os.path.isfile(os.path.join(directory, f"{scenario.token}_{s:04d}.npz"))]
    written = len(write_samples(synth14_samples(scenario, missing), directory)) if missing else 0
    return ExportCount(written, len(steps) - len(missing))


def export_synth14(
    types: Sequence[str],
    seeds: Sequence[int],
    directory: str,
    stride: int = 5,
    workers: int = 1,
    progress: bool = False,
) -> ExportCount:
    """Write the samples of every (type, seed) Synth14 scenario (every ``stride``-th log step) to ``directory``,
    over ``workers`` processes; sample files already there are kept and not computed again (a stopped export
    resumes). Files are named ``<type>_<seed>_<step>.npz`` whatever the number of workers."""
    os.makedirs(directory, exist_ok=True)
    tasks = [(name, seed, stride, directory) for name in types for seed in seeds]
    counts: List[ExportCount] = []
    bar = tqdm(total=len(tasks), unit="scenario", disable=not progress)
    if workers <= 1:
        for task in tasks:
            counts.append(_export_scenario(task))
            bar.update()
    else:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(workers) as pool:
            for count in pool.map(_export_scenario, tasks, chunksize=4):
                counts.append(count)
                bar.update()
    bar.close()
    return ExportCount(sum(c.written for c in counts), sum(c.existing for c in counts))


# ------------------------------------------------------------------------------------------------ storage
def write_samples(samples: Iterable[TrainingSample], directory: str) -> List[str]:
    """One compressed ``<name>.npz`` per sample with GameFormer-Planner's keys; returns the paths.

    The ego future's validity is written only where the log ends within the horizon (a whole future leaves the file
    exactly GameFormer-Planner's). Each file is written under a temporary name and renamed when complete, so an
    interrupted export never leaves a truncated ``.npz`` behind (a resumed export skips the files that exist).
    """
    os.makedirs(directory, exist_ok=True)
    paths = []
    for sample in samples:
        path = os.path.join(directory, f"{sample.name}.npz")
        arrays = {FILE_KEY_OF_INPUT.get(k, k): v for k, v in sample.arrays.items()}
        if EGO_VALID_KEY in arrays and np.all(arrays[EGO_VALID_KEY] == 1):  # a whole future: GameFormer-Planner's keys
            del arrays[EGO_VALID_KEY]
        partial = path + ".partial"
        with open(partial, "wb") as f:
            np.savez_compressed(f, **arrays)
        os.replace(partial, path)
        paths.append(path)
    return paths


_KEY_OF = {**FILE_KEY_OF_INPUT, **{k: k for k in TARGET_KEYS}}
#: The keys of a sample read (:func:`read_sample`, :class:`SampleSet`, :class:`SampleFiles`).
SAMPLE_KEYS = tuple(_KEY_OF) + (EGO_VALID_KEY,)


#: Per sample key, the channels (last axis) that change sign when a sample is mirrored about the ego's x axis (the
#: current heading): lateral positions, headings, lateral velocities and accelerations, yaw rates.
MIRRORED_CHANNELS: Dict[str, Tuple[int, ...]] = {
    "ego_agent_past": (EgoFeature.Y, EgoFeature.HEADING, EgoFeature.VY, EgoFeature.AY),
    "neighbor_agents_past": (
        NeighborFeature.Y,
        NeighborFeature.HEADING,
        NeighborFeature.VY,
        NeighborFeature.YAW_RATE,
    ),
    "map_lanes": (LaneFeature.Y, LaneFeature.HEADING),
    "map_crosswalks": (PolylineFeature.Y, PolylineFeature.HEADING),
    "route_lanes": (PolylineFeature.Y, PolylineFeature.HEADING),
    "ego_agent_future": (1, 2),
    "neighbor_agents_future": (1, 2),
    EGO_VALID_KEY: (),
}


def mirror_samples(batch: Mapping[str, torch.Tensor], flags: torch.Tensor) -> Dict[str, torch.Tensor]:
    """The batch with the samples where ``flags`` ``(B,)`` is True mirrored about the ego's x axis (y -> -y in the
    ego frame), the world seen in a mirror: every lateral position, heading, lateral velocity and acceleration and
    yaw rate changes sign (:data:`MIRRORED_CHANNELS`), everything else (x, speeds along the heading, sizes, types,
    traffic lights, the ordering of agents and map elements, the padding's zeros) stays. A training augmentation:
    right-hand traffic becomes left-hand traffic and a left turn a right one, as in the mirrored scene's features
    (``tests/test_training.py`` builds them); mirroring twice gives the batch back.

    :raises KeyError: for a key without a mirroring rule (a new input must say how it mirrors).
    """
    unknown = sorted(set(batch) - set(MIRRORED_CHANNELS))
    if unknown:
        raise KeyError(f"no mirroring rule for {unknown}")
    flags = flags.to(torch.bool)
    if not bool(flags.any()):
        return dict(batch)
    out = {}
    for key, values in batch.items():
        channels = list(MIRRORED_CHANNELS[key])
        if not channels:
            out[key] = values
            continue
        sign = torch.ones(values.shape[-1], dtype=values.dtype, device=values.device)
        sign[channels] = -1.0
        rows = flags.to(values.device).view(-1, *([1] * (values.dim() - 1)))
        out[key] = torch.where(rows, values * sign, values)
    return out


def sample_paths(directory: str) -> List[str]:
    """The ``*.npz`` sample files of ``directory``, sorted by name.

    :raises FileNotFoundError: when the directory holds no sample.
    """
    paths = sorted(glob.glob(os.path.join(directory, "*.npz")))
    if not paths:
        raise FileNotFoundError(f"no training samples (*.npz) in {directory!r}")
    return paths


#: Bucket of :func:`scenario_type_counts` for sample files not named after a Synth14 scenario type.
OTHER_TYPE = "other"


def scenario_type_of(path: str) -> Optional[str]:
    """The Synth14 scenario type of a sample file named ``<type>_<seed>_<step>.npz`` (what ``te-planner dataset``
    writes), or None for any other name (nuPlan samples are named by log and scenario token)."""
    from nuplan_te_planner.scenarios.families import FAMILIES

    name = os.path.basename(os.fspath(path))
    parts = name[: -len(".npz")].rsplit("_", 2) if name.endswith(".npz") else []
    if len(parts) == 3 and parts[1].isdigit() and parts[2].isdigit() and parts[0] in FAMILIES:
        return parts[0]
    return None


def scenario_type_counts(paths: Iterable[str]) -> Dict[str, int]:
    """Sample files per Synth14 scenario type, sorted by type; other names count under :data:`OTHER_TYPE`."""
    counts: Dict[str, int] = {}
    for path in paths:
        kind = scenario_type_of(path) or OTHER_TYPE
        counts[kind] = counts.get(kind, 0) + 1
    return dict(sorted(counts.items()))


def missing_scenario_types(train_paths: Iterable[str], valid_paths: Iterable[str]) -> List[str]:
    """The Synth14 scenario types that ``valid_paths`` holds and ``train_paths`` does not (sorted): a model trained
    on such a split is validated on situations it never saw (e.g. after an export that stopped half-way)."""
    seen = set(scenario_type_counts(train_paths))
    return [t for t in scenario_type_counts(valid_paths) if t != OTHER_TYPE and t not in seen]


def read_sample(path: str, neighbors: Optional[int] = None) -> Dict[str, np.ndarray]:
    """One sample file -> float32 arrays keyed by :data:`INPUT_NAMES` and the two target names.

    :param neighbors: keep only the first rows of ``neighbor_agents_future`` (GameFormer trains on the first 10).
    :raises KeyError: when the file lacks a key; ``ValueError`` (naming the file) when it cannot be read.
    """
    try:
        with np.load(path) as data:
            missing = [key for key in _KEY_OF.values() if key not in data]
            if missing:
                raise KeyError(f"{path} lacks {missing}")
            arrays = {name: np.asarray(data[key], dtype=np.float32) for name, key in _KEY_OF.items()}
            if EGO_VALID_KEY in data:
                arrays[EGO_VALID_KEY] = np.asarray(data[EGO_VALID_KEY], dtype=np.float32).reshape(TARGET_STEPS)
            else:  # GameFormer-Planner's and Synth14's files: the whole future is logged
                arrays[EGO_VALID_KEY] = np.ones(TARGET_STEPS, dtype=np.float32)
    except (OSError, ValueError, EOFError) as error:  # zip / npy errors of a damaged file
        raise ValueError(f"sample file {path!r} is corrupt or not a sample: {error}") from error
    if neighbors is not None:
        arrays["neighbor_agents_future"] = arrays["neighbor_agents_future"][:neighbors]
    return arrays


class SampleFiles(torch.utils.data.Dataset):
    """Sample files read one at a time when indexed (for torch's ``DataLoader``, with worker processes): memory does
    not grow with the number of files. ``set[i]`` is a dict of float32 tensors, as :class:`SampleSet`'s."""

    def __init__(self, paths: Sequence[str], neighbors: Optional[int] = None) -> None:
        if not len(paths):
            raise FileNotFoundError("no training samples given")
        # one numpy array of strings instead of a list: forked DataLoader workers do not copy it by touching refcounts
        self.paths = np.array([os.fspath(p) for p in paths])
        self.neighbors = neighbors

    @classmethod
    def from_directory(cls, directory: str, neighbors: Optional[int] = None) -> SampleFiles:
        """Every ``*.npz`` of ``directory`` (sorted by name); see :func:`read_sample` for ``neighbors``."""
        return cls(sample_paths(directory), neighbors)

    @classmethod
    def from_directories(cls, directories: Sequence[str], neighbors: Optional[int] = None) -> SampleFiles:
        """Every ``*.npz`` of each directory in turn (a mix of sources, e.g. Synth14 and recorded logs); each
        directory must hold samples."""
        return cls([path for directory in directories for path in sample_paths(directory)], neighbors)

    @property
    def names(self) -> List[str]:
        return [os.path.splitext(os.path.basename(str(p)))[0] for p in self.paths]

    def by_scenario_type(self) -> Dict[str, SampleFiles]:
        """The files split by Synth14 scenario type (the keys of :func:`scenario_type_counts`), one
        :class:`SampleFiles` each."""
        groups: Dict[str, List[str]] = {}
        for path in self.paths:
            groups.setdefault(scenario_type_of(str(path)) or OTHER_TYPE, []).append(str(path))
        return {kind: SampleFiles(groups[kind], self.neighbors) for kind in sorted(groups)}

    def __len__(self) -> int:
        return len(self.paths)

    def __getitem__(self, index: int) -> Dict[str, torch.Tensor]:
        return {k: torch.from_numpy(v) for k, v in read_sample(str(self.paths[index]), self.neighbors).items()}


class SampleSet(torch.utils.data.Dataset):
    """A directory of sample files held in memory as stacked float32 tensors (about 100 kB per sample; for small
    sets: :class:`SampleFiles` streams them).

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
        paths = sample_paths(directory)
        samples = [read_sample(path, neighbors) for path in paths]
        arrays = {k: torch.from_numpy(np.stack([sample[k] for sample in samples])) for k in SAMPLE_KEYS}
        return cls(arrays, [os.path.splitext(os.path.basename(p))[0] for p in paths])

    def __len__(self) -> int:
        return len(self.names)

    def __getitem__(self, index: int) -> Dict[str, torch.Tensor]:
        return {k: v[index] for k, v in self.arrays.items()}


def iterate_batches(
    dataset: torch.utils.data.Dataset, batch_size: int, workers: int = 0, pin_memory: bool = False
) -> Iterator[Dict[str, torch.Tensor]]:
    """The samples of ``dataset`` in order, as dicts of stacked tensors of ``batch_size`` (the last may be smaller).

    A :class:`SampleSet` is sliced in memory; any other dataset is read by a ``DataLoader`` with ``workers``.
    """
    if isinstance(dataset, SampleSet):
        for start in range(0, len(dataset), batch_size):
            yield {k: v[start : start + batch_size] for k, v in dataset.arrays.items()}
        return
    # a generator of its own: a DataLoader draws its workers' seed from it, and must leave the global RNG (the
    # training's dropout stream) alone
    yield from torch.utils.data.DataLoader(
        dataset,
        batch_size=batch_size,
        shuffle=False,
        num_workers=workers,
        pin_memory=pin_memory,
        generator=torch.Generator().manual_seed(0),
    )


def _token_counts(neighbors_past: torch.Tensor, lanes: torch.Tensor, crosswalks: torch.Tensor) -> torch.Tensor:
    from nuplan_te_planner.model.modules import actor_padding, segment_padding

    real_segments = (~segment_padding(lanes)).sum(dim=(1, 2)) + (~segment_padding(crosswalks)).sum(dim=(1, 2))
    return (~actor_padding(neighbors_past)).sum(dim=1) + real_segments


def sample_token_counts(dataset: torch.utils.data.Dataset, workers: int = 0) -> torch.Tensor:
    """``(len(dataset),)`` the scene tokens of each sample that the model's padding trim keeps: real neighbours,
    lane segments and crosswalk segments (for ordering batches by size, ``TrainConfig.bucket_batches``)."""
    keys = ("neighbor_agents_past", "map_lanes", "map_crosswalks")
    counts = [_token_counts(*(batch[k] for k in keys)) for batch in iterate_batches(dataset, 256, workers)]
    return torch.cat(counts)
