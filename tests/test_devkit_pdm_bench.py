"""The PDM-Closed side-by-side benchmark: one run_simulation call for both planners, figures from nuPlan's files.

Skips without nuplan-devkit (the command needs its run_simulation script)."""

from __future__ import annotations

import pytest

pytest.importorskip("nuplan", reason="nuplan-devkit is not installed (see README, section nuPlan)")
pd = pytest.importorskip("pandas")

from nuplan_te_planner.devkit.pdm_closed_bench import (  # noqa: E402
    PDM_CLOSED_NAME,
    TUPLAN_GARAGE_SEARCH_PATH,
    format_table,
    read_results,
    side_by_side_command,
)


def test_both_planners_run_in_one_call_with_the_same_workers_and_threads(tmp_path):
    command = side_by_side_command(str(tmp_path), "closed_loop_nonreactive_agents", "te_gameformer_synth14", 2, 1)
    assert "planner=[te_gameformer_synth14,pdm_closed_planner]" in command
    assert "worker=single_machine_thread_pool" in command and "worker.max_workers=2" in command
    assert "planner.te_gameformer_synth14.torch_threads=1" in command
    search = next(part for part in command if part.startswith("hydra.searchpath="))
    assert all(entry in search for entry in TUPLAN_GARAGE_SEARCH_PATH)
    # nuPlan's aggregator only scores output folders that name the challenge
    assert f"output_dir={tmp_path / 'closed_loop_nonreactive_agents'}" in command
    assert "worker=sequential" in side_by_side_command(str(tmp_path), "open_loop_boxes", "te_gameformer", 1, 1)


def test_each_worker_kind_names_nuplans_worker_config(tmp_path):
    def worker_parts(kind):
        command = side_by_side_command(str(tmp_path), "closed_loop_nonreactive_agents", "te", 2, 1, worker_kind=kind)
        return [part for part in command if part.startswith("worker")]

    assert worker_parts("sequential") == ["worker=sequential"]
    assert worker_parts("thread_pool") == ["worker=single_machine_thread_pool", "worker.max_workers=2"]
    assert worker_parts("ray") == ["worker=ray_distributed", "worker.threads_per_node=2"]
    with pytest.raises(ValueError, match="worker_kind"):
        worker_parts("processes")


def test_the_figures_and_the_ratio_come_from_nuplans_runner_report_and_aggregator(tmp_path):
    rows = []
    for planner, medians in (("te_gameformer_synth14", [0.10, 0.12, 0.30]), (PDM_CLOSED_NAME, [0.20, 0.25, 0.40])):
        for k, median in enumerate(medians):
            rows.append(
                dict(
                    succeeded=True,
                    planner_name=planner,
                    scenario_name=f"s{k}",
                    compute_trajectory_runtimes_median=median,
                    compute_trajectory_runtimes_mean=median + 0.01,
                )
            )
    pd.DataFrame(rows).to_parquet(tmp_path / "runner_report.parquet")
    (tmp_path / "aggregator_metric").mkdir()
    scores = pd.DataFrame(
        [
            dict(scenario="final_score", planner_name="te_gameformer_synth14", score=0.95),
            dict(scenario="final_score", planner_name=PDM_CLOSED_NAME, score=0.97),
            dict(scenario="s0", planner_name=PDM_CLOSED_NAME, score=0.5),
        ]
    )
    scores.to_parquet(tmp_path / "aggregator_metric" / "closed_loop_nonreactive_agents_weighted_average.parquet")
    table = read_results(str(tmp_path))
    te, pdm = table["te_gameformer_synth14"], table[PDM_CLOSED_NAME]
    assert te["step_median_ms"] == pytest.approx(120.0) and pdm["step_median_ms"] == pytest.approx(250.0)
    assert te["score"] == 0.95 and pdm["score"] == 0.97 and te["succeeded"] == te["simulations"] == 3
    assert te["step_mean_ms"] == pytest.approx(1000 * (0.52 / 3 + 0.01))
    assert "step median 0.48" in format_table(table, "te_gameformer_synth14")
