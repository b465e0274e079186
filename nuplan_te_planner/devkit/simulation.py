"""Command lines for nuPlan's ``run_simulation`` with this package's Hydra configs (``te-planner nuplan`` uses it).

nuPlan's entry point is the script ``nuplan/planning/script/run_simulation.py`` (the devkit has no console command
for it). This package's config groups (``planner``, ``scenario_builder``, ``scenario_filter``) live in the
repository's ``config/`` folder and join nuPlan's through ``hydra.searchpath``; that override replaces nuPlan's list,
so its two entries are repeated.
"""

from __future__ import annotations

import importlib.util
import os
import sys
from pathlib import Path
from typing import List, Optional, Sequence

from nuplan_te_planner.devkit import DEVKIT_HINT
from nuplan_te_planner.runner.simulation import CHALLENGES

#: The repository's Hydra config folder (``config/planner``, ``config/scenario_builder``, ``config/scenario_filter``).
CONFIG_DIR = Path(__file__).resolve().parents[2] / "config"
NUPLAN_SEARCH_PATH = ("pkg://nuplan.planning.script.config.common", "pkg://nuplan.planning.script.experiments")


def config_dir() -> Path:
    """:data:`CONFIG_DIR`; :raises FileNotFoundError: where the package was installed without its repository."""
    if not (CONFIG_DIR / "planner").is_dir():
        raise FileNotFoundError(
            f"the Hydra configs are not at {CONFIG_DIR}: install the planner from its repository with "
            "`pip install -e .` (make install), or pass hydra.searchpath yourself"
        )
    return CONFIG_DIR


def search_path_override(extra: Sequence[str] = ()) -> str:
    """``hydra.searchpath=[file://<config>, <extra>..., nuPlan's two]``."""
    entries = [f"file://{config_dir()}", *extra, *NUPLAN_SEARCH_PATH]
    return f"hydra.searchpath=[{', '.join(entries)}]"


def devkit_script(module: str = "nuplan.planning.script.run_simulation") -> str:
    """Path of one of the devkit's scripts (default ``run_simulation.py``); :raises ImportError: without the devkit."""
    try:
        spec = importlib.util.find_spec(module)
    except ModuleNotFoundError:
        spec = None
    if spec is None or spec.origin is None:
        raise ImportError(DEVKIT_HINT)
    return spec.origin


def run_simulation_script() -> str:
    """Path of the devkit's ``run_simulation.py``; :raises ImportError: without the devkit."""
    return devkit_script()


def one_blas_thread_environment() -> dict:
    """``OMP`` / ``MKL`` / ``OpenBLAS`` thread counts of 1 for the variables the caller has not set: one BLAS
    thread per simulation process (nuPlan's workers and this package's benchmarks run one process per core)."""
    names = ("OMP_NUM_THREADS", "MKL_NUM_THREADS", "OPENBLAS_NUM_THREADS")
    return {name: "1" for name in names if name not in os.environ}


def simulation_command(
    challenge: str,
    planner: str = "te_gameformer",
    output_dir: Optional[str] = None,
    scenario_builder: str = "synth14",
    scenario_filter: str = "synth14",
    overrides: Sequence[str] = (),
    python: Optional[str] = None,
    extra_search_path: Sequence[str] = (),
) -> List[str]:
    """The argv of one ``run_simulation`` call.

    :param challenge: one of :data:`CHALLENGES`. :param planner: a planner config name (several: ``"[a,b]"``).
    :param scenario_builder: / :param scenario_filter: config names; ``synth14`` needs
        ``NUPLAN_SIMULATION_ALLOW_ANY_BUILDER=1`` in the environment; real nuPlan data uses e.g. ``nuplan`` and
        ``test14-random`` (the filter files of the GameFormer-Planner repository).
    :param overrides: further Hydra overrides, verbatim.
    :param extra_search_path: more Hydra config sources (e.g. another package's planner configs), after this
        package's and before nuPlan's.
    """
    if challenge not in CHALLENGES:
        raise ValueError(f"challenge must be one of {CHALLENGES}, got {challenge!r}")
    command = [
        python or sys.executable,
        run_simulation_script(),
        f"+simulation={challenge}",
        f"planner={planner}",
        f"scenario_builder={scenario_builder}",
        f"scenario_filter={scenario_filter}",
        search_path_override(extra_search_path),
    ]
    if output_dir is not None:
        command.append(f"output_dir={output_dir}")
    return command + list(overrides)
