"""The nuPlan adapter: the only package of ``nuplan_te_planner`` that imports nuplan-devkit.

* :mod:`.scene_builder`: ``PlannerInput`` (history buffer, traffic lights) + the map API ->
  :class:`~nuplan_te_planner.scene.Scene`.
* :mod:`.planner`: :class:`~.planner.TEGameFormerPlanner`, the ``AbstractPlanner`` that ``run_simulation`` runs
  (``planner=te_gameformer``).
* :mod:`.gpkg`: writes a Synth14 or recorded-log map as a nuPlan GeoPackage, by name, into a maps root.
* :mod:`.scenario`: Synth14 scenarios as ``AbstractScenario`` over that map, and their scenario builder.
* :mod:`.simulation`: command lines for nuPlan's ``run_simulation`` with this package's Hydra configs.
* :mod:`.submission_check`: the leaderboard's gRPC path (submission server + ``RemotePlanner``) beside in-process.

Importing a submodule without the devkit raises :class:`ImportError` with the install hint below; nothing else in the
project imports this package.
"""

from __future__ import annotations

DEVKIT_HINT = (
    "nuplan-devkit is not installed. It is not on PyPI: clone github.com/motional/nuplan-devkit and run "
    "`pip install --no-deps -e <clone>` plus the packages listed in README.md (section 'nuPlan'), in the Python "
    "that runs this planner."
)


def require_devkit() -> None:
    """Raise :class:`ImportError` with :data:`DEVKIT_HINT` unless ``nuplan`` imports."""
    try:
        import nuplan  # noqa: F401
    except ImportError as error:
        raise ImportError(DEVKIT_HINT) from error
