"""Held-out tables of a checkpoint against constant velocity, per source (``te-planner evaluate``).

A sample's source: the ``source`` column of the real-log exporter's manifest (``samples.csv`` beside the split
folders: ``ngsim``, ``nuscenes``, ``waymo``, ...), ``synth14`` for a file named after a Synth14 scenario type, else
``other`` (nuPlan samples). Every table gives the model (gate off unless thresholds are given) and the constant-velocity
baseline (:func:`~.trainer.constant_velocity_metrics`) on the same frames, their ratio, and the best of six fixed
kinematic modes (:func:`~.trainer.kinematic_fan_paths`): what a learned multimodal forecast has to beat; beside it the
best of the six paths of the ``kinematic_fan`` motion prior
(:func:`~nuplan_te_planner.model.modules.kinematic_fan_anchor`), where a model trained with that prior starts.
"""

from __future__ import annotations

import csv
import os
from typing import Dict, List, Optional, Sequence, Tuple

from nuplan_te_planner.features.layout import AGENT_TYPE_NAMES
from nuplan_te_planner.model import GameFormer
from nuplan_te_planner.training.reallog_samples import MANIFEST
from nuplan_te_planner.training.samples import SampleFiles, scenario_type_of
from nuplan_te_planner.training.trainer import EGO_BEHAVIOURS, constant_velocity_metrics, evaluate

#: (metric key, column title): the plan head, the neighbours' best of 6 and most likely mode, all and moving ones.
COLUMNS = (
    ("planner_ade", "plan ADE"),
    ("planner_fde", "plan FDE"),
    ("planner_along_ade", "plan along-path"),
    ("planner_across_ade", "plan across-path"),
    ("predictor_ade", "best-of-6 ADE"),
    ("predictor_fde", "best-of-6 FDE"),
    ("predictor_miss_rate", "miss rate"),
    ("predictor_likely_ade", "most likely ADE"),
    ("predictor_likely_fde", "most likely FDE"),
    ("predictor_moving_ade", "moving best-of-6 ADE"),
    ("predictor_likely_moving_ade", "moving most likely ADE"),
)


def _manifest_sources(directory: str) -> Dict[str, str]:
    for candidate in (os.path.join(directory, MANIFEST), os.path.join(os.path.dirname(directory), MANIFEST)):
        if os.path.isfile(candidate):
            with open(candidate, newline="") as f:
                return {row["sample"]: row["source"] for row in csv.DictReader(f)}
    return {}


def samples_by_source(samples: SampleFiles) -> Dict[str, SampleFiles]:
    """``samples`` split by source (see the module's docstring), sorted by name."""
    manifests: Dict[str, Dict[str, str]] = {}
    groups: Dict[str, List[str]] = {}
    for path in map(str, samples.paths):
        directory = os.path.dirname(os.path.abspath(path))
        if directory not in manifests:
            manifests[directory] = _manifest_sources(directory)
        name = os.path.splitext(os.path.basename(path))[0]
        source = manifests[directory].get(name) or ("synth14" if scenario_type_of(path) else "other")
        groups.setdefault(source, []).append(path)
    return {source: SampleFiles(groups[source], samples.neighbors) for source in sorted(groups)}


def evaluation_rows(
    model: GameFormer, samples: SampleFiles, thresholds: Optional[Sequence[float]] = None, batch_size: int = 32
) -> List[dict]:
    """Per source and for all: ``{"source", "frames", "model": metrics, "cv": metrics, "fan": metrics,
    "prior_fan": metrics}`` (the fan: :func:`~.trainer.kinematic_fan_paths`, six fixed kinematic modes for the
    neighbours; the prior's fan: the paths of the ``kinematic_fan`` motion prior). The model's and constant
    velocity's metrics hold the neighbours' per agent type (:func:`format_type_rows`) and the plan's per logged ego
    behaviour too (:func:`format_behaviour_rows`)."""
    model.set_thresholds(thresholds)
    groups = samples_by_source(samples)
    if len(groups) > 1:
        groups["all"] = samples
    return [
        {
            "source": source,
            "frames": len(group),
            "model": evaluate(model, group, batch_size, by_type=True, by_behaviour=True),
            "cv": constant_velocity_metrics(group, by_type=True, by_behaviour=True),
            "fan": constant_velocity_metrics(group, fan="speed_scaled"),
            "prior_fan": constant_velocity_metrics(group, fan="kinematic_fan"),
        }
        for source, group in groups.items()
    ]


def scenario_type_rows(
    model: GameFormer, samples: SampleFiles, thresholds: Optional[Sequence[float]] = None, batch_size: int = 32
) -> List[dict]:
    """Per Synth14 scenario type of ``samples`` (files named after one, :func:`~.samples.scenario_type_of`; the
    others left out), sorted by type: ``{"scenario_type": type, "frames", "model": metrics, "cv": metrics}``. A
    fine-tune that forgets one family's behaviour (a lane change, a pull-away) shows here, not in the pooled Synth14
    row."""
    model.set_thresholds(thresholds)
    groups: Dict[str, List[str]] = {}
    for path in map(str, samples.paths):
        kind = scenario_type_of(path)
        if kind is not None:
            groups.setdefault(kind, []).append(path)
    rows = []
    for kind in sorted(groups):
        group = SampleFiles(groups[kind], samples.neighbors)
        rows.append(
            {
                "scenario_type": kind,
                "frames": len(group),
                "model": evaluate(model, group, batch_size),
                "cv": constant_velocity_metrics(group),
            }
        )
    return rows


#: (metric key, column title) of :func:`format_scenario_type_rows`.
SCENARIO_TYPE_COLUMNS = (
    ("planner_ade", "plan ADE"),
    ("planner_fde", "plan FDE"),
    ("planner_across_ade", "plan across-path"),
    ("predictor_ade", "best-of-6 ADE"),
    ("predictor_likely_ade", "most likely ADE"),
)


def format_scenario_type_rows(rows: Sequence[dict]) -> str:
    """A Markdown table of :func:`scenario_type_rows`: per Synth14 scenario type its frames and per column the
    model's value against constant velocity's and the ratio."""
    titles = " | ".join(f"{title} m (CV, ratio)" for _, title in SCENARIO_TYPE_COLUMNS)
    lines = [
        f"| scenario type | frames | {titles} |",
        "| --- | ---: |" + " ---: |" * len(SCENARIO_TYPE_COLUMNS),
    ]
    nan = float("nan")
    for row in rows:
        cells = [_ratio_cell(row["model"].get(key, nan), row["cv"].get(key, nan)) for key, _ in SCENARIO_TYPE_COLUMNS]
        lines.append(f"| {row['scenario_type']} | {row['frames']} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def _ratio_cell(model: float, cv: float) -> str:
    """``model (cv, model / cv x)``."""
    return f"{model:.3f} ({cv:.3f}, {model / cv if cv else float('nan'):.2f}x)"


def format_rows(rows: Sequence[dict]) -> str:
    """A Markdown table: per source the model's value, constant velocity's, and the ratio (model / CV)."""
    lines = [
        "| source | frames | "
        + " | ".join(title + " m (CV, ratio)" for _, title in COLUMNS if "miss" not in title)
        + " | miss rate (CV) | agent-decodes | fixed fan's best-of-6 ADE m (ratio to CV) "
        "| the kinematic-fan prior's best-of-6 ADE m (ratio) |",
        "| --- | ---: |" + " ---: |" * (len(COLUMNS) + 3),
    ]
    for row in rows:
        cells = []
        for key, title in COLUMNS:
            model, cv = row["model"].get(key, float("nan")), row["cv"].get(key, float("nan"))
            if "miss" in title:
                continue
            cells.append(_ratio_cell(model, cv))
        nan = float("nan")
        miss = f"{row['model'].get('predictor_miss_rate', nan):.3f} ({row['cv'].get('predictor_miss_rate', nan):.3f})"
        decodes = f"{row['model'].get('agent_decodes', nan):.2f}"
        fan, cv_ade = row.get("fan", {}).get("predictor_ade", nan), row["cv"].get("predictor_ade", nan)
        fan_cell = f"{fan:.3f} ({fan / cv_ade if cv_ade else nan:.2f}x)"
        prior = row.get("prior_fan", {}).get("predictor_ade", nan)
        prior_cell = f"{prior:.3f} ({prior / cv_ade if cv_ade else nan:.2f}x)"
        lines.append(
            f"| {row['source']} | {row['frames']} | "
            + " | ".join(cells)
            + f" | {miss} | {decodes} | {fan_cell} | {prior_cell} |"
        )
    return "\n".join(lines)


def _group_table(
    rows: Sequence[dict],
    group_title: str,
    count_title: str,
    groups: Sequence[str],
    count_key: str,
    columns: Sequence[Tuple[str, str]],
) -> str:
    """A Markdown table per source and group: the group's count (``count_key`` of the model's metrics, groups with
    none left out) and per column (metric key, title) the model's value against constant velocity's and the ratio.
    The keys are format strings of the group's name (``{group}``)."""
    lines = [
        f"| source | {group_title} | {count_title} | "
        + " | ".join(f"{title} m (CV, ratio)" for _, title in columns)
        + " |",
        "| --- | --- | ---: |" + " ---: |" * len(columns),
    ]
    nan = float("nan")
    for row in rows:
        for group in groups:
            count = row["model"].get(count_key.format(group=group), 0.0)
            if not count:
                continue
            cells = [
                _ratio_cell(row["model"].get(key.format(group=group), nan), row["cv"].get(key.format(group=group), nan))
                for key, _ in columns
            ]
            label = group.replace("_", " ")
            lines.append(f"| {row['source']} | {label} | {int(count)} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


#: (metric key, column title) of :func:`format_type_rows`.
TYPE_COLUMNS = (("predictor_{group}_ade", "best-of-6 ADE"), ("predictor_likely_{group}_ade", "most likely ADE"))


def format_type_rows(rows: Sequence[dict]) -> str:
    """A Markdown table of the neighbours per source and agent type (types with none left out): how many (with a
    logged end), the best-of-6 and the most likely mode's ADE against constant velocity's and the ratio. A
    forecast that is right for cars and wrong for pedestrians shows here, not in the pooled table."""
    return _group_table(rows, "agent type", "neighbours", AGENT_TYPE_NAMES, "predictor_{group}_agents", TYPE_COLUMNS)


#: (metric key, column title) of :func:`format_behaviour_rows`.
BEHAVIOUR_COLUMNS = (("planner_{group}_ade", "plan ADE"), ("planner_{group}_fde", "plan FDE"))


def format_behaviour_rows(rows: Sequence[dict]) -> str:
    """A Markdown table of the plan head per source and logged ego behaviour (speeding up / steady / standing /
    slowing over the logged future, :func:`~.trainer.ego_behaviours`; behaviours with no frame left out): frames,
    the plan's ADE and FDE against a constant-velocity ego's and the ratio. A plan that anticipates speed changes but
    drifts where the driver holds their speed, or creeps where they stand, shows here, not in the pooled table."""
    return _group_table(rows, "logged ego", "frames", EGO_BEHAVIOURS, "planner_{group}_frames", BEHAVIOUR_COLUMNS)
