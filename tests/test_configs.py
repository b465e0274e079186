"""The Hydra configs under config/ (devkit-free: the yaml itself; tests/test_devkit_adapter.py instantiates them)."""

from __future__ import annotations

import argparse
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from nuplan_te_planner.entropy import NORMALIZATIONS
from nuplan_te_planner.model.checkpoint import SHIPPED_CHECKPOINT_REALLOG_THRESHOLDS, SHIPPED_CHECKPOINT_THRESHOLDS
from nuplan_te_planner.planner import CANDIDATE_SOURCES, SHIPPED_CHECKPOINT_OPTIONS
from nuplan_te_planner.scenarios.families import FAMILIES
from nuplan_te_planner.scoring import FORECAST_MODES

CONFIG_DIR = Path(__file__).resolve().parents[1] / "config"
#: The paper's thresholds per preset (Test14-random [30, 28]; Test14-hard [30, 25], [40, 30] for R-CLS), and those
#: calibrated for the shipped Synth14 checkpoint on Synth14 and on recorded-log frames (checkpoints/MODEL_CARD.md).
PRESET_THRESHOLDS = {
    "te_gameformer_synth14": SHIPPED_CHECKPOINT_THRESHOLDS,
    "te_gameformer_reallogs": SHIPPED_CHECKPOINT_REALLOG_THRESHOLDS,
    "te_gameformer": (30.0, 28.0),
    "te_gameformer_test14_hard": (30.0, 25.0),
    "te_gameformer_test14_hard_reactive": (40.0, 30.0),
    "te_gameformer_ungated": None,
}


def _preset(name: str):
    config = OmegaConf.load(CONFIG_DIR / "planner" / f"{name}.yaml")
    assert list(config.keys()) == [name], "a nuPlan planner yaml holds one top-level key: the planner's name"
    return config[name]


def test_every_planner_yaml_is_a_known_preset():
    assert sorted(p.stem for p in (CONFIG_DIR / "planner").glob("*.yaml")) == sorted(PRESET_THRESHOLDS)


@pytest.mark.parametrize("name", sorted(PRESET_THRESHOLDS))
def test_preset_thresholds_and_options(name):
    preset = _preset(name)
    assert preset._target_ == "nuplan_te_planner.devkit.planner.TEGameFormerPlanner"
    thresholds = preset.thresholds
    assert (None if thresholds is None else tuple(float(t) for t in thresholds)) == PRESET_THRESHOLDS[name]
    assert preset.planner_name == name
    assert preset.entropy_normalization in NORMALIZATIONS
    assert preset.forecast_mode in FORECAST_MODES
    assert set(preset.candidate_sources) <= set(CANDIDATE_SOURCES)
    assert preset.freeze_ego is False


#: What the Synth14 preset sets apart from the thresholds: the options the shipped checkpoint runs best with in closed
#: loop (checkpoints/MODEL_CARD.md), as the planner and the command line's ``--preset synth14`` name them.
SYNTH14_OPTIONS = {
    name: list(value) if isinstance(value, tuple) else value
    for name, value in SHIPPED_CHECKPOINT_OPTIONS.items()
    if name != "thresholds"
}


def test_presets_differ_only_in_thresholds_and_name():
    def options(name):
        preset = OmegaConf.to_container(_preset(name), resolve=False)
        return {k: v for k, v in preset.items() if k not in ("thresholds", "planner_name")}

    for name in PRESET_THRESHOLDS:
        shipped = name in ("te_gameformer_synth14", "te_gameformer_reallogs")
        expected = {**options("te_gameformer"), **(SYNTH14_OPTIONS if shipped else {})}
        assert options(name) == expected, name


def test_synth14_scenario_filter_lists_every_family():
    config = OmegaConf.load(CONFIG_DIR / "scenario_filter" / "synth14.yaml")
    assert sorted(config.scenario_types) == sorted(FAMILIES)
    builder = OmegaConf.load(CONFIG_DIR / "scenario_builder" / "synth14.yaml")
    assert builder._target_ == "nuplan_te_planner.devkit.scenario.Synth14ScenarioBuilder"


@pytest.mark.parametrize("split", ["test14-random", "test14-hard", "val14"])
def test_split_filters_hold_the_published_splits(split):
    published = CONFIG_DIR.parents[1] / "shared" / "nuplan" / "splits" / f"{split}.yaml"
    if not published.exists():
        pytest.skip(f"{published} is absent (../shared holds the published splits)")
    ours = OmegaConf.load(CONFIG_DIR / "scenario_filter" / f"{split.replace('-', '_')}.yaml")
    assert OmegaConf.to_container(ours) == OmegaConf.to_container(OmegaConf.load(published))


def test_the_cli_names_the_shipped_checkpoints_gate_as_the_synth14_preset_does():
    from nuplan_te_planner.cli import build_parser

    parser = build_parser()
    assert (
        parser.parse_args(["simulate", "--thresholds", "synth14"]).thresholds
        == PRESET_THRESHOLDS["te_gameformer_synth14"]
    )
    assert parser.parse_args(["simulate", "--thresholds", "30,25"]).thresholds == (30.0, 25.0)
    assert parser.parse_args(["simulate", "--thresholds", "none"]).thresholds is None
    assert SHIPPED_CHECKPOINT_OPTIONS["thresholds"] == PRESET_THRESHOLDS["te_gameformer_synth14"]


@pytest.mark.parametrize("preset", ["synth14", "reallogs"])
def test_the_cli_preset_is_its_yaml_and_options_beside_it_override_it(preset):
    from nuplan_te_planner.cli import _planner_spec, build_parser
    from nuplan_te_planner.runner.suite import PlannerSpec

    parser = build_parser()
    yaml = _preset(f"te_gameformer_{preset}")
    for command in (["simulate"], ["render", "--type", "changing_lane"]):
        spec = _planner_spec(parser.parse_args([*command, "--preset", preset]))
        assert spec.thresholds == tuple(float(t) for t in yaml.thresholds)
        assert spec.forecast_mode == yaml.forecast_mode and spec.hybrid_horizon_s == yaml.hybrid_horizon_s
        assert tuple(spec.candidate_sources) == tuple(yaml.candidate_sources)
        assert spec.progress_on_route_only is yaml.progress_on_route_only
        assert spec.lane_changes is yaml.lane_changes
        assert _planner_spec(parser.parse_args([*command, "--preset", preset, "--lane-changes"])).lane_changes
        given = parser.parse_args(
            [*command, "--preset", preset, "--thresholds", "none", "--forecast-mode", "weighted"]
        )
        assert (_planner_spec(given).thresholds, _planner_spec(given).forecast_mode) == (None, "weighted")
        assert _planner_spec(given).hybrid_horizon_s == yaml.hybrid_horizon_s
        assert _planner_spec(parser.parse_args(command)) == PlannerSpec("te_planner")  # no preset: the defaults


def test_every_planner_option_of_the_runner_is_an_option_of_simulate_and_render():
    """A new PlannerSpec field is reachable from the command line (and by --preset) without a second list to keep."""
    from nuplan_te_planner.cli import PLANNER_OPTIONS, build_parser

    parser = build_parser()
    subparsers = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    assert {"thresholds", "forecast_mode", "candidate_sources", "hybrid_horizon_s"} <= set(PLANNER_OPTIONS)
    for command in ("simulate", "render"):
        dests = {action.dest for action in subparsers.choices[command]._actions}
        assert set(PLANNER_OPTIONS) <= dests, (command, set(PLANNER_OPTIONS) - dests)


def test_the_submission_image_serves_a_preset_and_checkpoint_of_the_repository_as_the_check_runs_them():
    """submission/: the entry point starts run_submission_planner.py with the Hydra arguments that
    ``te-planner submission-check`` gives it (output_dir, planner, this package's configs before nuPlan's two), and
    the Dockerfile's default preset and checkpoint are files of the repository."""
    import re
    import shlex

    from nuplan_te_planner.devkit.simulation import NUPLAN_SEARCH_PATH

    root = CONFIG_DIR.parent
    script = (root / "submission" / "entrypoint.sh").read_text()
    command = shlex.split(script[script.index("conda run") :].replace("\\\n", " "))
    assert command[command.index("python") + 1 : command.index("python") + 3][0] == "-u"
    assert command[command.index("-u") + 1].endswith("nuplan/planning/script/run_submission_planner.py")
    hydra_args = command[command.index("-u") + 2 :]
    assert [a.split("=", 1)[0] for a in hydra_args] == ["output_dir", "planner", "hydra.searchpath"]
    searchpath = hydra_args[2].split("=", 1)[1].strip("[]").split(", ")
    assert searchpath[0].endswith("/config") and tuple(searchpath[1:]) == NUPLAN_SEARCH_PATH
    default_preset = re.search(r"TE_PLANNER_PRESET:-(\w+)", hydra_args[1]).group(1)
    dockerfile = (root / "submission" / "Dockerfile").read_text()
    assert re.search(r"^ARG PLANNER=(\w+)$", dockerfile, re.M).group(1) == default_preset
    assert (CONFIG_DIR / "planner" / f"{default_preset}.yaml").is_file()
    checkpoint = re.search(r"^ARG CHECKPOINT=(\S+)$", dockerfile, re.M).group(1)
    assert (root / checkpoint).is_file(), f"the Dockerfile's default checkpoint {checkpoint} is not in the repository"
