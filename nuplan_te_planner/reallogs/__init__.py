"""Recorded logs as scenarios: ScenarioNet's ScenarioDescription and CommonRoad XML importers, windows cut into
Synth14's :class:`~nuplan_te_planner.scenarios.scenario.Scenario` type, and the suite of a folder of logs.

Nothing here imports nuPlan. Bad input never stops a run of many files: :func:`load_suite` skips a file it cannot
import and records why (:class:`~.scenarios.SkippedWindow`).
"""

from __future__ import annotations

import functools
import logging
import os
from typing import Iterable, List, Optional, Sequence, Tuple

from nuplan_te_planner.reallogs.log import LogImportError, RecordedLog
from nuplan_te_planner.reallogs.scenarios import SkippedWindow, WindowConfig, scenarios_of_log
from nuplan_te_planner.scenarios.scenario import Scenario

logger = logging.getLogger(__name__)

#: file endings the importers read
LOG_SUFFIXES = (".pkl", ".xml")


def import_log(path: str) -> RecordedLog:
    """The log of one file: ``.pkl`` ScenarioDescription, ``.xml`` CommonRoad.

    :raises LogImportError: unreadable, refused or unsupported (the message names the file).
    """
    if path.endswith(".pkl"):
        from nuplan_te_planner.reallogs.scenarionet import import_scenario_description

        return import_scenario_description(path)
    if path.endswith(".xml"):
        from nuplan_te_planner.reallogs.commonroad import import_commonroad

        return import_commonroad(path)
    raise LogImportError(f"{path}: unknown log format (expected {' or '.join(LOG_SUFFIXES)})")


def find_log_files(paths: Iterable[str]) -> List[str]:
    """Every log file under ``paths`` (files, folders searched recursively, ScenarioNet databases through their
    mapping), sorted, each once.

    :raises FileNotFoundError: a path does not exist.
    """
    from nuplan_te_planner.reallogs.scenarionet import MAPPING_FILE, SUMMARY_FILE, database_files

    found: List[str] = []
    for path in paths:
        if os.path.isfile(path):
            found.append(os.path.abspath(path))
            continue
        if not os.path.isdir(path):
            raise FileNotFoundError(f"{path}: no such file or folder")
        for folder, dirs, files in os.walk(path):
            dirs.sort()
            if SUMMARY_FILE in files and MAPPING_FILE in files:
                try:
                    found.extend(os.path.abspath(f) for f in database_files(folder))
                    continue
                except (LogImportError, ValueError, OSError) as error:
                    logger.warning("%s: not read as a ScenarioNet database (%s); searching it for files", folder, error)
            found.extend(
                os.path.abspath(os.path.join(folder, f))
                for f in sorted(files)
                if f.endswith(LOG_SUFFIXES) and f not in (SUMMARY_FILE, MAPPING_FILE)
            )
    return sorted(dict.fromkeys(found))


@functools.lru_cache(maxsize=4)
def log_scenarios(
    path: str, config: Optional[WindowConfig] = None
) -> Tuple[Tuple[Scenario, ...], Tuple[SkippedWindow, ...]]:
    """The scenarios of one file and its skips (an unreadable file is one skip); cached per process."""
    config = config or WindowConfig()
    try:
        log = import_log(path)
    except (LogImportError, OSError) as error:
        return (), (SkippedWindow(path, str(error)),)
    for note in log.notes:
        logger.info("%s: %s", path, note)
    scenarios, skipped = scenarios_of_log(log, config)
    return tuple(scenarios), tuple(skipped)


def load_suite(
    paths: Sequence[str], config: Optional[WindowConfig] = None
) -> Tuple[List[Tuple[str, int, str]], List[SkippedWindow]]:
    """``(file, index in the file, token)`` of every scenario under ``paths``, and what was skipped with why."""
    entries: List[Tuple[str, int, str]] = []
    skipped: List[SkippedWindow] = []
    for path in find_log_files(paths):
        scenarios, skips = log_scenarios(path, config)
        entries.extend((path, k, s.token) for k, s in enumerate(scenarios))
        skipped.extend(skips)
    return entries, skipped


__all__ = [
    "LOG_SUFFIXES",
    "LogImportError",
    "RecordedLog",
    "SkippedWindow",
    "WindowConfig",
    "find_log_files",
    "import_log",
    "load_suite",
    "log_scenarios",
]
