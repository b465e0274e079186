"""nuPlan scenarios -> training samples, against the devkit: on a Synth14 scenario served through nuPlan's
AbstractScenario interface, the samples equal the devkit-free ones of the same log frame (agents, ego, targets; the
map comes from the exported GeoPackage, so it is only checked for shape and content)."""

from __future__ import annotations

import logging

import numpy as np
import pytest

pytest.importorskip("nuplan", reason="nuplan-devkit is not installed (see README, section nuPlan)")
pytest.importorskip("geopandas", reason="geopandas (a nuplan-devkit dependency) is not installed")

from nuplan_te_planner.devkit.scenario import build_scenario  # noqa: E402
from nuplan_te_planner.devkit.training_data import export_scenarios, scenario_samples  # noqa: E402
from nuplan_te_planner.training import FILE_KEYS, SampleSet, synth14_samples  # noqa: E402

TYPE = "following_lane_with_lead"


@pytest.fixture(scope="module")
def scenario(tmp_path_factory):
    return build_scenario(TYPE, 1000, str(tmp_path_factory.mktemp("maps")))


def test_nuplan_samples_equal_the_devkit_free_ones(scenario):
    iteration = 30
    ours = scenario_samples(scenario, [iteration])[0]
    native = synth14_samples(scenario.synth14, [scenario.synth14.start_step + iteration])[0]
    for key in ("ego_agent_past", "neighbor_agents_past", "ego_agent_future", "neighbor_agents_future"):
        np.testing.assert_allclose(ours.arrays[key], native.arrays[key], atol=1e-4, err_msg=key)
    assert np.any(ours.arrays["neighbor_agents_future"] != 0)
    lanes, route = ours.arrays["map_lanes"], ours.arrays["route_lanes"]
    assert lanes.shape == (40, 50, 7) and np.any(lanes[0] != 0) and np.any(route[0] != 0)


def test_export_writes_files_and_skips_short_scenarios(scenario, tmp_path, caplog):
    class Short:
        """A scenario whose log ends before 8 s of future (iterations beyond it)."""

        token, log_name = "short", "synth14_short"
        map_api = scenario.map_api

        def __getattr__(self, name):
            return getattr(scenario, name)

        def get_number_of_iterations(self):
            return scenario.get_number_of_iterations() + 200

    with caplog.at_level(logging.WARNING, logger="nuplan_te_planner.devkit.training_data"):
        summary = export_scenarios([scenario, Short()], str(tmp_path), stride=50)
    assert summary.samples == 3 and summary.scenarios == 2 and summary.skipped == ("short",)
    assert export_scenarios([scenario], str(tmp_path), stride=50).existing == 3  # written before: kept
    assert "skipping scenario short" in caplog.text
    loaded = SampleSet.from_directory(str(tmp_path))
    assert len(loaded) == 3
    with np.load(sorted(tmp_path.glob("*.npz"))[0]) as data:
        assert set(data.files) == set(FILE_KEYS)


def test_cli_exports_scenarios_chosen_by_nuplans_config(tmp_path, capsys):
    from nuplan_te_planner.cli import main

    out = str(tmp_path / "samples")
    overrides = ["scenario_filter.scenario_types=[changing_lane]", "scenario_builder.first_seed=1000"]
    args = ["nuplan-dataset", "--scenario-builder", "synth14", "--scenario-filter", "synth14", "--out", out]
    assert main([*args, "--stride", "75", *overrides]) == 0
    assert "2 samples written, 0 already there, from 1 of 1 scenarios" in capsys.readouterr().out
    names = [
        "synth14_changing_lane_changing_lane_1000_0000.npz",
        "synth14_changing_lane_changing_lane_1000_0075.npz",
    ]
    assert sorted(p.name for p in (tmp_path / "samples").glob("*.npz")) == names


def test_cli_export_runs_on_nuplans_worker_pool_and_skips_written_files(tmp_path, capsys):
    from nuplan_te_planner.cli import main

    out = tmp_path / "samples"
    overrides = [
        "scenario_filter.scenario_types=[changing_lane,stopping_with_lead]",
        "scenario_builder.first_seed=1000",
        "worker=single_machine_thread_pool",
        "worker.max_workers=2",
    ]
    args = ["nuplan-dataset", "--scenario-builder", "synth14", "--scenario-filter", "synth14", "--out", str(out)]
    assert main([*args, "--stride", "75", *overrides]) == 0
    assert "4 samples written, 0 already there, from 2 of 2 scenarios" in capsys.readouterr().out
    files = sorted(out.glob("*.npz"))
    assert len(files) == 4 and any("stopping_with_lead" in f.name for f in files)
    stamp = files[0].stat().st_mtime_ns
    files[-1].unlink()
    assert main([*args, "--stride", "75", *overrides]) == 0
    assert "1 samples written, 3 already there, from 2 of 2 scenarios" in capsys.readouterr().out
    assert files[0].stat().st_mtime_ns == stamp
