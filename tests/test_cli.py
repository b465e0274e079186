"""The command line: simulate writes nuPlan-style results; render draws a run."""

from __future__ import annotations

import argparse
import csv
import importlib.util

import pytest

from nuplan_te_planner.cli import main


def test_simulate_writes_the_leaderboard_and_metric_files(tmp_path, capsys):
    out = tmp_path / "res"
    code = main(
        [
            "simulate",
            "--planner",
            "expert_replay",
            "--types",
            "stopping_with_lead",
            "changing_lane",
            "--workers",
            "1",
            "--quiet",
            "--out",
            str(out),
        ]
    )
    assert code == 0
    printed = capsys.readouterr().out
    assert "| all | 2 |" in printed and "OLS" in printed and "R-CLS" in printed
    rows = list(csv.reader(open(out / "leaderboard.csv")))
    assert rows[0] == ["scenario type", "scenarios", "OLS", "NR-CLS", "R-CLS"]
    assert [r[0] for r in rows[1:]] == ["changing_lane", "stopping_with_lead", "all"]
    assert all(float(v) > 90.0 for r in rows[1:] for v in r[2:])
    metrics = list(csv.DictReader(open(out / "metrics_closed_loop_nonreactive_agents.csv")))
    assert len(metrics) == 2 and "no_ego_at_fault_collisions" in metrics[0]
    assert (out / "runtime.csv").is_file() and (out / "leaderboard.md").is_file()


def test_caller_mistakes_are_clear_errors(tmp_path, capsys):
    code = main(
        [
            "simulate",
            "--planner",
            "expert_replay",
            "--types",
            "flying_car",
            "--workers",
            "1",
            "--quiet",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 2 and "unknown scenario types ['flying_car']" in capsys.readouterr().err
    code = main(
        [
            "simulate",
            "--planner",
            "te_planner",
            "--checkpoint",
            str(tmp_path / "missing.pth"),
            "--types",
            "stopping_with_lead",
            "--workers",
            "1",
            "--quiet",
            "--out",
            str(tmp_path),
        ]
    )
    assert code == 2 and "does not exist" in capsys.readouterr().err
    args = ["simulate", "--planner", "te_planner", "--forecast-mode", "psychic", "--workers", "1", "--quiet"]
    assert main([*args, "--out", str(tmp_path)]) == 2
    assert "forecast_mode must be one of" in capsys.readouterr().err
    assert main([*args[:3], "--hybrid-horizon", "0.5", "--workers", "1", "--quiet", "--out", str(tmp_path)]) == 2
    assert "hybrid_horizon_s must lie in [1, 8)" in capsys.readouterr().err
    assert main([*args[:3], "--candidate-sources", "magic", "--workers", "1", "--quiet", "--out", str(tmp_path)]) == 2
    assert "candidate_sources must be a non-empty subset" in capsys.readouterr().err


def test_render_draws_frames_and_the_te_plot(tmp_path):
    pytest.importorskip("matplotlib", reason="pictures need matplotlib (pip install '.[viz]')")
    args = ["render", "--type", "low_magnitude_speed", "--seed", "1", "--every", "7.0", "--checkpoint", "random"]
    code = main([*args, "--out", str(tmp_path)])
    assert code == 0
    pngs = sorted(p.name for p in tmp_path.glob("*.png"))
    assert "low_magnitude_speed_1_te_levels.png" in pngs and len(pngs) >= 3
    assert all((tmp_path / p).stat().st_size > 10_000 for p in pngs)


def test_nuplan_prints_run_simulation_commands_or_says_the_devkit_is_missing(capsys):
    status = main(["nuplan", "--challenge", "all", "--dry-run", "worker=sequential"])
    captured = capsys.readouterr()
    if importlib.util.find_spec("nuplan") is None:
        assert status == 2 and "nuplan-devkit is not installed" in captured.err
        return
    assert status == 0
    lines = captured.out.strip().splitlines()
    assert len(lines) == 3
    for line, challenge in zip(
        lines, ("open_loop_boxes", "closed_loop_nonreactive_agents", "closed_loop_reactive_agents")
    ):
        assert f"+simulation={challenge}" in line and "planner=te_gameformer" in line
        assert "scenario_builder=synth14" in line and line.endswith("worker=sequential")
        assert f"/{challenge}" in line  # nuPlan's aggregator needs the challenge in the output path


def test_simulate_over_several_seeds_gives_the_seed_table_and_the_worst_per_type(tmp_path, capsys):
    from nuplan_te_planner.cli import _seeds

    assert _seeds("2-5,9") == [2, 3, 4, 5, 9] and _seeds("0,1") == [0, 1] and _seeds("7") == [7]
    with pytest.raises(argparse.ArgumentTypeError):
        _seeds("two-eleven")
    types = ["stopping_with_lead", "changing_lane"]
    args = ["simulate", "--planner", "expert_replay", "--challenge", "closed_loop_nonreactive_agents", "--seeds",
            "2-3", "--types", *types, "--workers", "1", "--quiet", "--out", str(tmp_path)]  # fmt: skip
    assert main(args) == 0
    out = capsys.readouterr().out
    assert "seeds 2-3" in out and "per seed" in out and "the worst scenario per type" in out
    with open(tmp_path / "metrics_closed_loop_nonreactive_agents.csv", newline="") as f:
        scores = {row["scenario"]: float(row["score"]) for row in csv.DictReader(f)}
    assert sorted(scores) == sorted(f"{t}_{s}" for t in types for s in (2, 3))  # one per type and seed
    with open(tmp_path / "leaderboard_seeds.csv", newline="") as f:
        rows = {row["seed"]: row for row in csv.DictReader(f)}
    assert set(rows) == {"2", "3", "all"} and rows["all"]["scenarios"] == "4"
    mean = 100 * sum(scores.values()) / len(scores)
    assert float(rows["all"]["NR-CLS"]) == pytest.approx(mean, abs=0.01)
    assert int(rows["all"]["NR-CLS < 80"]) == sum(v < 0.8 for v in scores.values())
    with open(tmp_path / "worst.csv", newline="") as f:
        worst = {row["scenario type"]: row for row in csv.DictReader(f)}
    for t in types:
        low = min((v, int(k.rsplit("_", 1)[1])) for k, v in scores.items() if k.startswith(t))
        assert worst[t]["worst NR-CLS (seed)"] == f"{100 * low[0]:.2f} ({low[1]})"
