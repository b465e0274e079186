"""Training samples from recorded logs (``te-planner dataset --source reallogs``): the same ``.npz`` frames as for
Synth14 (GameFormer-Planner's processed-data layout, :mod:`.samples`), cut from the importers' logs
(:mod:`nuplan_te_planner.reallogs`).

* **Egos**: every vehicle that is observed without a gap for the 2 s of past and at least ``min_future_steps`` after
  it, and that travels at least ``min_ego_travel_m`` over its track (the logged ego of nuScenes / Waymo always,
  moving or not). NGSIM has no logged ego; in nuScenes and Waymo the other vehicles multiply the samples. Each ego's
  route is the lane sequence of its own logged path (the importers' Viterbi match), its features are the planner's
  (:class:`~nuplan_te_planner.features.FeatureBuilder`), so a sample is a frame as the planner would see it.
* **Unobserved future steps are masked, not invented**: a neighbour's steps that its track does not hold are zero
  (GameFormer-Planner's padding rule), the ego's future past the end of its track is zero with 0 in
  ``ego_agent_future_valid`` (the loss and the metrics leave those steps out).
* **Splits by group, never by frame**: a ScenarioNet file is a group of its own; a CommonRoad scenario's group is its
  location (``USA_US101-10_1_T-1`` -> ``USA_US101``: the NGSIM scenarios of one location are cut from the same
  recording and share vehicles). Groups go to ``train`` / ``valid`` / ``test`` by the patterns given, the others by a
  stable hash of the group's name (:func:`split_of`), so that no window of a held-out file is trained on.

Nothing here imports nuPlan.
"""

from __future__ import annotations

import csv
import fnmatch
import hashlib
import json
import logging
import os
import re
from dataclasses import asdict, dataclass
from typing import Dict, List, Optional, Sequence, Tuple

import numpy as np

from nuplan_te_planner.features import FeatureBuilder
from nuplan_te_planner.reallogs import find_log_files, import_log
from nuplan_te_planner.reallogs.log import LogImportError, RecordedLog
from nuplan_te_planner.reallogs.scenarios import WindowConfig, cut_scenario, file_stem, longest_span
from nuplan_te_planner.scene import AgentType
from nuplan_te_planner.training.samples import TARGET_STEPS, TrainingSample, future_targets, make_sample, write_samples

logger = logging.getLogger(__name__)

SPLITS = ("train", "valid", "test")
#: The model's history: 20 steps of 0.1 s before the current one.
PAST_STEPS = 20
#: Written beside the split folders: one row per sample (its file, group, split, ego, step, logged future steps).
MANIFEST = "samples.csv"
_DONE_DIR = ".done"  # one marker per finished log file (a stopped export resumes after the last one)


@dataclass(frozen=True)
class RealLogSampleConfig:
    """Which frames of a recorded log become samples (steps of 0.1 s, metres)."""

    stride: int = 5  # log steps between an ego's samples
    min_future_steps: int = 10  # the ego's logged future a sample needs (1 s); the rest of the 8 s is masked
    min_ego_travel_m: float = 5.0  # a vehicle that travels less over its track is not an ego (the logged ego is)


@dataclass(frozen=True)
class SplitRule:
    """Which split a group goes to: the first pattern list (fnmatch, on the group name) that matches, else by the
    hash of the name (``valid_share`` / ``test_share`` of the hash range)."""

    valid_groups: Tuple[str, ...] = ()
    test_groups: Tuple[str, ...] = ()
    train_groups: Tuple[str, ...] = ()
    valid_share: float = 0.15
    test_share: float = 0.15


_COMMONROAD_ID = re.compile(r"^([A-Z]{2,3}_[A-Za-z0-9]+)-\d+_\d+(_T-\d+)?$")


def group_of(log: RecordedLog) -> str:
    """The split group of a log: ``<source>/<location>`` for a CommonRoad benchmark id (``USA_US101-10_1_T-1`` ->
    ``ngsim/USA_US101``), ``<source>/<file stem>`` otherwise."""
    stem = file_stem(log.path)
    if log.path.endswith(".xml"):
        match = _COMMONROAD_ID.match(stem)
        if match:
            return f"{log.source}/{match.group(1)}"
    return f"{log.source}/{stem}"


def split_of(group: str, rule: SplitRule = SplitRule()) -> str:
    """``train``, ``valid`` or ``test`` for a group (see :class:`SplitRule`); the same for a name on every machine."""
    for split, patterns in (("test", rule.test_groups), ("valid", rule.valid_groups), ("train", rule.train_groups)):
        if any(fnmatch.fnmatchcase(group, pattern) for pattern in patterns):
            return split
    position = int(hashlib.sha256(group.encode()).hexdigest()[:8], 16) / 16**8
    if position < rule.test_share:
        return "test"
    if position < rule.test_share + rule.valid_share:
        return "valid"
    return "train"


def _training_window(config: RealLogSampleConfig) -> WindowConfig:
    """A window over an ego's whole track: 2 s of past, then everything up to the track's last step."""
    return WindowConfig(
        past_steps=PAST_STEPS,
        min_past_steps=PAST_STEPS,
        min_duration_steps=1,
        preferred_duration_steps=1,
        max_duration_steps=10**6,
        min_future_steps=config.min_future_steps,
        min_ego_travel_m=config.min_ego_travel_m,
        max_off_map_m=float("inf"),  # a sample's ego may leave the lanes (the closed loop's scenarios may not)
    )


def sample_egos(log: RecordedLog, config: RealLogSampleConfig) -> List[Tuple[int, int, int]]:
    """``(track index, first, last)`` of every track that can be a sample's ego, in track order."""
    tracks = log.tracks
    out = []
    for k in np.flatnonzero(tracks.agent_type == int(AgentType.VEHICLE)):
        first, last = longest_span(tracks.observed[:, k])
        if last - first < PAST_STEPS + 1 + config.min_future_steps:  # the past, the current step, the future
            continue
        is_sdc = tracks.track_tokens[k] == log.sdc_track
        travel = float(np.linalg.norm(tracks.pose[last, k, :2] - tracks.pose[first, k, :2]))
        if is_sdc or travel >= config.min_ego_travel_m:
            out.append((int(k), first, last))
    return out


def _safe(text: str) -> str:
    return re.sub(r"[^A-Za-z0-9.-]+", "-", text).strip("-")


def _padded(values: np.ndarray, steps: int, fill: float = 0.0) -> np.ndarray:
    """``values`` cut or padded with ``fill`` to ``steps`` rows."""
    out = np.full((steps,) + values.shape[1:], fill, dtype=values.dtype)
    out[: min(steps, len(values))] = values[:steps]
    return out


def log_samples(
    log: RecordedLog, config: RealLogSampleConfig = RealLogSampleConfig(), builder: Optional[FeatureBuilder] = None
) -> Tuple[List[TrainingSample], List[str]]:
    """Every sample of ``log`` and a note per ego that gave none (why)."""
    builder = builder or FeatureBuilder()
    window = _training_window(config)
    samples: List[TrainingSample] = []
    notes: List[str] = []
    stem = _safe(file_stem(log.path))
    for k, first, last in sample_egos(log, config):
        token = log.tracks.track_tokens[k]
        try:
            scenario = cut_scenario(log, k, first, last, window)
        except ValueError as error:
            notes.append(f"ego {token}: {error}")
            continue
        ego, agents = scenario.ego, scenario.agents
        length = len(scenario.time_s)
        for step in range(PAST_STEPS, length - config.min_future_steps, config.stride):
            future = slice(step + 1, step + 1 + TARGET_STEPS)
            scene = scenario.scene(step)
            features = builder.build(scene)
            targets = future_targets(
                features,
                scene.ego.current_pose,
                _padded(ego.pose[future], TARGET_STEPS),
                agents.track_tokens,
                _padded(agents.pose[future], TARGET_STEPS),
                _padded(agents.observed[future], TARGET_STEPS, False),
                _padded(np.ones(len(ego.pose[future]), bool), TARGET_STEPS, False),
            )
            name = f"{_safe(log.source)}_{stem}_{_safe(token)}_{first + step:04d}"
            samples.append(make_sample(name, features, targets))
    return samples, notes


@dataclass(frozen=True)
class FileExport:
    """What one log file gave: its group and split, samples per split, notes (skipped egos, a skipped file)."""

    path: str
    source: str
    group: str
    split: str
    samples: int
    notes: Tuple[str, ...] = ()
    rows: Tuple[Tuple[str, int, int], ...] = ()  # (sample name, ego future steps logged, step) per sample


def _done_path(out_dir: str, path: str) -> str:
    digest = hashlib.sha256(os.path.abspath(path).encode()).hexdigest()[:12]
    return os.path.join(out_dir, _DONE_DIR, f"{_safe(file_stem(path))}-{digest}.json")


def export_log_file(path: str, out_dir: str, config: RealLogSampleConfig, rule: SplitRule) -> FileExport:
    """The samples of one file into ``out_dir/<split>/``; a file already exported (its marker) is not read again.
    A file that cannot be imported gives no sample and a note; nothing raises for bad data."""
    marker = _done_path(out_dir, path)
    if os.path.isfile(marker):
        with open(marker) as f:
            saved = json.load(f)
        return FileExport(**{**saved, "notes": tuple(saved["notes"]), "rows": tuple(map(tuple, saved["rows"]))})
    try:
        log = import_log(path)
    except (LogImportError, OSError) as error:
        return FileExport(path, "", "", "", 0, (f"not imported: {error}",))
    group = group_of(log)
    split = split_of(group, rule)
    samples, notes = log_samples(log, config)
    write_samples(samples, os.path.join(out_dir, split))
    rows = tuple(
        (s.name, int(s.arrays["ego_agent_future_valid"].sum()), int(s.name.rsplit("_", 1)[1])) for s in samples
    )
    result = FileExport(path, log.source, group, split, len(samples), tuple(notes), rows)
    os.makedirs(os.path.dirname(marker), exist_ok=True)
    with open(marker + ".partial", "w") as f:
        json.dump(asdict(result), f)
    os.replace(marker + ".partial", marker)
    return result


SETTINGS_FILE = "export.json"


def _check_settings(out_dir: str, config: RealLogSampleConfig, rule: SplitRule) -> None:
    """A resumed export must cut and split as the first one did (a file already done keeps its split): another
    setting in the same folder is refused, naming the folder."""
    settings = {
        "config": asdict(config),
        "rule": {k: list(v) if isinstance(v, tuple) else v for k, v in asdict(rule).items()},
    }
    path = os.path.join(out_dir, SETTINGS_FILE)
    if os.path.isfile(path):
        with open(path) as f:
            saved = json.load(f)
        if saved != settings:
            raise ValueError(
                f"{out_dir} holds an export with other settings ({saved}); export into another folder or remove it"
            )
        return
    with open(path, "w") as f:
        json.dump(settings, f, indent=1)


def _export_task(task) -> FileExport:
    return export_log_file(*task)


def export_reallogs(
    paths: Sequence[str],
    out_dir: str,
    config: RealLogSampleConfig = RealLogSampleConfig(),
    rule: SplitRule = SplitRule(),
    workers: int = 1,
) -> List[FileExport]:
    """Samples of every log file under ``paths`` (folders searched recursively) into ``out_dir/{train,valid,test}``,
    and ``out_dir/samples.csv``; a stopped export resumes at the first file it had not finished."""
    files = find_log_files(paths)
    os.makedirs(out_dir, exist_ok=True)
    _check_settings(out_dir, config, rule)
    tasks = [(path, out_dir, config, rule) for path in files]
    if workers <= 1:
        results = [_export_task(task) for task in tasks]
    else:
        from concurrent.futures import ProcessPoolExecutor

        with ProcessPoolExecutor(workers) as pool:
            results = list(pool.map(_export_task, tasks))
    with open(os.path.join(out_dir, MANIFEST), "w", newline="") as f:
        writer = csv.writer(f)
        writer.writerow(["sample", "source", "file", "group", "split", "ego_future_steps"])
        for result in results:
            for name, future_steps, _ in result.rows:
                writer.writerow(
                    [name, result.source, os.path.basename(result.path), result.group, result.split, future_steps]
                )
    return results


def export_table(results: Sequence[FileExport]) -> str:
    """Samples per source and split, files and groups per source, as a Markdown table."""
    counts: Dict[str, Dict[str, int]] = {}
    groups: Dict[str, set] = {}
    files: Dict[str, int] = {}
    for r in results:
        source = r.source or "(not imported)"
        counts.setdefault(source, dict.fromkeys(SPLITS, 0))
        if r.split:
            counts[source][r.split] += r.samples
        groups.setdefault(source, set()).add(r.group)
        files[source] = files.get(source, 0) + 1
    lines = ["| source | files | groups | train | valid | test |", "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for source in sorted(counts):
        c = counts[source]
        lines.append(
            f"| {source} | {files[source]} | {len(groups[source] - {''})} | {c['train']} | {c['valid']} | {c['test']} |"
        )
    total = {s: sum(c[s] for c in counts.values()) for s in SPLITS}
    lines.append(f"| all | {sum(files.values())} | | {total['train']} | {total['valid']} | {total['test']} |")
    return "\n".join(lines)
