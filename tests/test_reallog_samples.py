"""Training samples from recorded logs: egos, masked futures, splits by group, resumable export, bad files, the
ego-future mask in the loss and the metrics, the per-source evaluation table, and a mixed training set."""

from __future__ import annotations

import csv
import glob
import json
import os
import pickle
import shutil

import numpy as np
import pytest
import torch

from nuplan_te_planner.reallogs import import_log
from nuplan_te_planner.reallogs.scenarios import longest_span
from nuplan_te_planner.training.loss import gameformer_loss, last_valid_step
from nuplan_te_planner.training.reallog_samples import (
    PAST_STEPS,
    RealLogSampleConfig,
    SplitRule,
    export_reallogs,
    group_of,
    log_samples,
    sample_egos,
    split_of,
)
from nuplan_te_planner.training.samples import EGO_VALID_KEY, SampleFiles, read_sample
from nuplan_te_planner.training.trainer import motion_metrics

DATA = os.path.join(os.path.dirname(__file__), "data", "reallogs")
NUSCENES = os.path.join(DATA, "nuscenes", "sd_nuscenes_v1.0-mini_scene-0757_trimmed.pkl")
US101 = os.path.join(DATA, "ngsim", "USA_US101-1_1_T-1.xml")
PEACH = os.path.join(DATA, "ngsim", "USA_Peach-4_8_T-1.xml")


@pytest.fixture(scope="module")
def nuscenes_samples():
    log = import_log(NUSCENES)
    return log, log_samples(log, RealLogSampleConfig(stride=10))


def test_egos_are_moving_vehicles_observed_long_enough_and_the_logged_ego(nuscenes_samples):
    log, _ = nuscenes_samples
    config = RealLogSampleConfig()
    egos = sample_egos(log, config)
    tokens = [log.tracks.track_tokens[k] for k, _, _ in egos]
    assert log.sdc_track in tokens and len(egos) > 1  # the other vehicles multiply the samples
    for k, first, last in egos:
        assert (first, last) == longest_span(log.tracks.observed[:, k])
        assert last - first >= PAST_STEPS + 1 + config.min_future_steps
        if log.tracks.track_tokens[k] != log.sdc_track:
            assert np.linalg.norm(log.tracks.pose[last, k, :2] - log.tracks.pose[first, k, :2]) >= 5.0


def test_samples_mask_the_future_the_log_does_not_hold(nuscenes_samples):
    _, (samples, notes) = nuscenes_samples
    assert samples and not notes
    partial = [s for s in samples if s.arrays[EGO_VALID_KEY].sum() < 80]
    assert partial, "the fixture's log ends within 8 s of some frames"
    for sample in samples:
        a = sample.arrays
        valid = a[EGO_VALID_KEY].astype(bool)
        assert valid[: RealLogSampleConfig().min_future_steps].all()  # at least 1 s logged
        assert not valid[np.argmin(valid) :].any() if not valid.all() else True  # a prefix: the log's end
        assert np.all(a["ego_agent_future"][~valid] == 0) and np.all(np.isfinite(a["ego_agent_future"]))
        assert np.allclose(a["ego_agent_past"][-1, :3], 0.0, atol=1e-6)  # the current pose is the frame's origin
        assert np.all(np.isfinite(a["neighbor_agents_future"]))
    # the ego's future steps continue its present motion (metres in the ego frame, 0.1 s apart)
    full = [s for s in samples if s.arrays[EGO_VALID_KEY].all()][0].arrays
    speed = float(np.hypot(*full["ego_agent_past"][-1, 3:5]))
    assert abs(np.linalg.norm(full["ego_agent_future"][0, :2]) - 0.1 * speed) < 0.5


def test_samples_are_deterministic():
    log = import_log(PEACH)
    first, _ = log_samples(log)
    second, _ = log_samples(import_log(PEACH))
    assert [s.name for s in first] == [s.name for s in second] and first
    for a, b in zip(first, second):
        for key in a.arrays:
            assert np.array_equal(a.arrays[key], b.arrays[key]), key


def test_groups_split_by_location_or_file_never_by_frame():
    assert group_of(import_log(US101)) == "ngsim/USA_US101"
    assert group_of(import_log(PEACH)) == "ngsim/USA_Peach"
    assert group_of(import_log(NUSCENES)) == "nuscenes/sd_nuscenes_v1.0-mini_scene-0757_trimmed"
    rule = SplitRule(test_groups=("ngsim/USA_Lanker",), valid_groups=("nuscenes/*0655",), train_groups=("ngsim/*",))
    assert split_of("ngsim/USA_Lanker", rule) == "test" and split_of("ngsim/USA_US101", rule) == "train"
    assert split_of("nuscenes/sd_nuscenes_v1.0-mini_scene-0655", rule) == "valid"
    hashed = [split_of(f"waymo/scene-{k}") for k in range(400)]
    assert hashed == [split_of(f"waymo/scene-{k}") for k in range(400)]  # stable
    shares = {s: hashed.count(s) / len(hashed) for s in ("train", "valid", "test")}
    assert 0.6 < shares["train"] < 0.8 and 0.08 < shares["valid"] < 0.22 and 0.08 < shares["test"] < 0.22


class _Hostile:
    def __init__(self, marker: str) -> None:
        self.marker = marker

    def __reduce__(self):
        return (os.makedirs, (self.marker,))


def test_export_writes_each_group_to_one_split_resumes_and_skips_bad_files(tmp_path):
    logs = tmp_path / "logs"
    logs.mkdir()
    for path in (US101, PEACH, NUSCENES):
        shutil.copy(path, logs / os.path.basename(path))
    (logs / "hostile.pkl").write_bytes(pickle.dumps(_Hostile(str(tmp_path / "ran"))))
    (logs / "empty.xml").write_bytes(b"")
    out = tmp_path / "samples"
    rule = SplitRule(test_groups=("ngsim/USA_Peach",), valid_groups=("nuscenes/*",), train_groups=("ngsim/*",))
    results = export_reallogs([str(logs)], str(out), RealLogSampleConfig(stride=10), rule)
    assert not os.path.exists(tmp_path / "ran")
    notes = {os.path.basename(r.path): r.notes for r in results if not r.source}
    assert set(notes) == {"hostile.pkl", "empty.xml"} and all("not imported" in n[0] for n in notes.values())
    with open(out / "samples.csv", newline="") as f:
        rows = list(csv.DictReader(f))
    assert {r["group"]: r["split"] for r in rows} == {
        "ngsim/USA_Peach": "test",
        "ngsim/USA_US101": "train",
        "nuscenes/sd_nuscenes_v1.0-mini_scene-0757_trimmed": "valid",
    }
    for row in rows:  # every sample lies in its group's split folder, and nowhere else
        assert os.path.isfile(out / row["split"] / f"{row['sample']}.npz")
    assert sum(len(glob.glob(str(out / s / "*.npz"))) for s in ("train", "valid", "test")) == len(rows)
    before = {p: os.path.getmtime(p) for p in glob.glob(str(out / "*" / "*.npz"))}
    again = export_reallogs([str(logs)], str(out), RealLogSampleConfig(stride=10), rule)  # resumed: nothing redone
    assert [r.samples for r in again] == [r.samples for r in results]
    assert {p: os.path.getmtime(p) for p in glob.glob(str(out / "*" / "*.npz"))} == before
    with pytest.raises(ValueError, match="other settings"):  # a resumed export cannot split otherwise
        export_reallogs([str(logs)], str(out), RealLogSampleConfig(stride=10), SplitRule(test_groups=("*",)))


def _outputs(batch: int, agents: int, levels: int = 2):
    generator = torch.Generator().manual_seed(0)
    out = {}
    for k in range(levels + 1):
        out[f"level_{k}_interactions"] = torch.randn(batch, agents, 6, 80, 4, generator=generator)
        out[f"level_{k}_scores"] = torch.randn(batch, agents, 6, generator=generator)
    return out


def test_the_loss_leaves_out_the_ego_future_past_the_log_end():
    outputs, plan = _outputs(3, 4), torch.randn(3, 80, 3)
    ego = torch.randn(3, 80, 3)
    neighbors = torch.randn(3, 3, 80, 3)
    full = torch.ones(3, 80)
    reference, _ = gameformer_loss(outputs, plan, ego, neighbors)
    same, _ = gameformer_loss(outputs, plan, ego, neighbors, ego_future_valid=full)
    assert torch.equal(reference.total, same.total)  # a whole future: GameFormer-Planner's terms exactly
    valid = full.clone()
    valid[1, 40:] = 0
    valid[2, 11:] = 0
    masked, _ = gameformer_loss(outputs, plan, ego, neighbors, ego_future_valid=valid)
    garbage = ego.clone()
    garbage[valid == 0] = 1e3
    changed, _ = gameformer_loss(outputs, plan, garbage, neighbors, ego_future_valid=valid)
    assert torch.allclose(masked.total, changed.total) and torch.isfinite(masked.total)
    assert not torch.allclose(masked.total, reference.total)
    assert last_valid_step(valid).tolist() == [79, 39, 10]


def test_metrics_average_the_logged_steps_and_split_moving_neighbours():
    t = torch.arange(1, 81, dtype=torch.float32) * 0.1
    ego = torch.zeros(1, 80, 3)
    ego[0, :, 0] = 10.0 * t
    plan = ego.clone()
    plan[0, :, 1] = 1.0  # 1 m to the side everywhere
    plan[0, 50:, 1] = 100.0  # far off after the log's end: must not count
    valid = torch.zeros(1, 80)
    valid[0, :50] = 1
    neighbors = torch.zeros(1, 2, 80, 3)
    neighbors[0, 0, :, 0] = 5.0 + 8.0 * t  # moves 64 m
    neighbors[0, 1, :, 0] = 20.0  # stands
    current = torch.tensor([[[5.0, 0.0], [20.0, 0.0]]])
    modes = torch.zeros(1, 3, 6, 80, 4)
    modes[0, 1:, :, :, :2] = neighbors[0, :, None, :, :2]
    modes[0, 1:, 1, :, 1] += 3.0  # mode 1 is 3 m off
    best = torch.zeros(1, 3, dtype=torch.long)
    likely = torch.ones(1, 3, dtype=torch.long)
    m = motion_metrics(plan, modes, best, ego, neighbors, None, valid, likely, current)
    assert m["planner_ade"] == pytest.approx(1.0) and m["planner_fde"] == pytest.approx(1.0)
    assert m["predictor_ade"] == 0.0 and m["predictor_likely_ade"] / m["predictor_likely_ade_n"] == pytest.approx(3)
    assert m["predictor_moving_ade_n"] == 80 and m["predictor_ade_n"] == 160  # one of the two moves
    assert m["predictor_likely_miss"] == 2 and m["predictor_miss"] == 0
    types = torch.tensor([[[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]]])  # a car (the mover) and a pedestrian (standing)
    typed = motion_metrics(plan, modes, best, ego, neighbors, None, valid, likely, current, types)
    assert {k: typed[k] for k in m} == m  # the pooled metrics stay
    assert typed["predictor_vehicle_ade_n"] == 80 and typed["predictor_pedestrian_ade_n"] == 80
    assert typed["predictor_bicycle_ade_n"] == 0
    assert typed["predictor_likely_pedestrian_ade"] / 80 == pytest.approx(3) and typed["predictor_pedestrian_ade"] == 0


def test_the_plan_metrics_per_logged_ego_behaviour_by_hand():
    from nuplan_te_planner.training.trainer import ego_behaviours

    t = torch.arange(1, 81, dtype=torch.float32) * 0.1
    future = torch.zeros(6, 80, 3)
    future[0, :, 0] = 10.0 * t  # holds 10 m/s
    future[1, :, 0] = 10.0 * t + 0.5 * t**2  # 10 m/s + 1 m/s^2: a mean 12 m/s over the logged 4 s
    future[2, :, 1] = 6.0 * t  # 6 m/s sideways in the ego frame (a path's length, not its x), from 8 m/s
    future[3, :, 0] = 10.0 * t  # logged for 0 steps
    future[4, :, 0] = 0.3 * t  # creeps at 0.3 m/s from 0.2 m/s: stands
    future[5, :, 0] = 0.45 * t**2 / 2  # pulls away at 0.45 m/s^2 from rest: a mean 1.8 m/s, speeding up
    valid = torch.ones(6, 80, dtype=torch.bool)
    valid[3] = False
    valid[1, 40:] = False
    current = torch.zeros(6, 5)
    current[:, 3] = torch.tensor([10.0, 10.0, 8.0, 10.0, 0.2, 0.0])
    groups = ego_behaviours(current, future, valid)
    assert groups["steady"].tolist() == [True, False, False, False, False, False]
    assert groups["speeding_up"].tolist() == [False, True, False, False, False, True]
    assert groups["slowing"].tolist() == [False, False, True, False, False, False]
    assert groups["standing"].tolist() == [False, False, False, False, True, False]
    plan = future.clone()
    plan[:, :, 1] += torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0, 6.0])[:, None]  # 1 / 2 / 3 ... m off the logged path
    modes, best = torch.zeros(6, 1, 6, 80, 4), torch.zeros(6, 1, dtype=torch.long)
    neighbors = torch.zeros(6, 0, 80, 3)
    m = motion_metrics(plan, modes, best, future, neighbors, ego_future_valid=valid, ego_current=current)
    assert m["planner_n"] == 5 and m["planner_steady_n"] == 1 and m["planner_slowing_n"] == 1
    assert m["planner_standing_ade"] == pytest.approx(5.0) and m["planner_speeding_up_n"] == 2
    assert m["planner_steady_ade"] == pytest.approx(1.0) and m["planner_speeding_up_ade"] == pytest.approx(2.0 + 6.0)
    assert m["planner_slowing_fde"] == pytest.approx(3.0)
    assert "planner_steady_ade" not in motion_metrics(plan, modes, best, future, neighbors, ego_future_valid=valid)


def test_evaluate_prints_a_table_per_source_and_trains_on_a_mix(tmp_path, capsys):
    from nuplan_te_planner.cli import main

    logs = tmp_path / "logs"
    logs.mkdir()
    for path in (US101, NUSCENES):
        shutil.copy(path, logs / os.path.basename(path))
    out = tmp_path / "real"
    assert main(["dataset", "--source", "reallogs", "--data", str(logs), "--out", str(out), "--stride", "20",
                 "--test-groups", "*"]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    assert "| ngsim | 1 | 1 | 0 | 0 |" in printed and "| nuscenes | 1 | 1 | 0 | 0 |" in printed
    assert main(["evaluate", "--samples", str(out / "test")]) == 0
    table, by_type = capsys.readouterr().out.split("The neighbours per agent type")
    by_type, by_behaviour = by_type.split("The plan head per logged ego behaviour")
    rows = {
        line.split("|")[1].strip(): line for line in table.splitlines() if line.startswith("| ") and "---" not in line
    }
    assert {"ngsim", "nuscenes", "all"} <= set(rows)
    typed = [line.split("|")[1:4] for line in by_type.splitlines() if line.startswith("| ") and "---" not in line]
    kinds = {(source.strip(), kind.strip()): int(count) for source, kind, count in typed[1:]}
    assert ("ngsim", "vehicle") in kinds and ("ngsim", "pedestrian") not in kinds  # NGSIM logs vehicles only
    assert kinds[("all", "vehicle")] == kinds[("ngsim", "vehicle")] + kinds.get(("nuscenes", "vehicle"), 0)
    assert "| plan along-path m (CV, ratio) | plan across-path m (CV, ratio) |" in table  # speed vs path
    behaviours = [
        line.split("|")[1:4] for line in by_behaviour.splitlines() if line.startswith("| ") and "---" not in line
    ]
    frames = {}
    for source, behaviour, count in behaviours[1:]:
        assert behaviour.strip() in ("speeding up", "steady", "standing", "slowing")
        frames[source.strip()] = frames.get(source.strip(), 0) + int(count)
    assert frames["all"] == frames["ngsim"] + frames.get("nuscenes", 0) == int(rows["all"].split("|")[2])
    assert main(["evaluate", "--samples", str(out / "test"), "--thresholds", "reallogs"]) == 0
    gated = capsys.readouterr().out
    assert "thresholds [135070.5312, 127436.1367]" in gated
    gated_all = [line for line in gated.splitlines() if line.startswith("| all |")][0]

    def decodes(line: str) -> float:  # the column before the two fixed fans'
        return float(line.rstrip(" |").split("|")[-3])

    assert decodes(gated_all) < decodes(rows["all"])  # the real-frame gate freezes agents: fewer decodes
    synth = tmp_path / "synth"
    assert main(["dataset", "--out", str(synth), "--types", "changing_lane", "--seeds", "900", "1", "--stride",
                 "120", "--quiet"]) == 0  # fmt: skip
    run = tmp_path / "run"
    args = ["train", "--train", str(synth), str(out / "test"), "--out", str(run), "--epochs", "1", "--batch-size",
            "4", "--max-steps-per-epoch", "2", "--score-temperature", "2.5", "--level-weights", "3,1,1",
            "--quiet"]  # fmt: skip
    assert main(args) == 0
    capsys.readouterr()
    with open(run / "run.json") as f:
        config = json.load(f)["config"]
    assert config["score_temperature_m"] == 2.5  # soft score targets, kept for --resume
    assert config["level_loss_weights"] == [3.0, 1.0, 1.0]
    files = SampleFiles.from_directories([str(synth), str(out / "test")])
    assert len(files) == len(glob.glob(str(synth / "*.npz"))) + len(glob.glob(str(out / "test" / "*.npz")))
    assert read_sample(str(files.paths[0]))[EGO_VALID_KEY].shape == (80,)
    assert os.path.isfile(run / "epoch_1.pth")


def test_the_kinematic_fan_keeps_speed_and_turns_both_ways():
    from nuplan_te_planner.training.trainer import kinematic_fan_paths

    t = torch.arange(1, 81, dtype=torch.float32) * 0.1
    current = torch.tensor([[2.0, 1.0, 0.0, 10.0, 0.0]])  # 10 m/s along +x
    paths = kinematic_fan_paths(current, t)[0]  # (6, 80, 2)
    assert paths.shape == (6, 80, 2)
    assert torch.allclose(paths[0, -1], torch.tensor([82.0, 1.0]))  # constant velocity
    assert torch.allclose(paths[1, -1], torch.tensor([50.0, 1.0])) and torch.allclose(paths[2], current[0, :2])
    assert torch.allclose(paths[3, -1], torch.tensor([102.0, 1.0]))
    steps = torch.linalg.norm(torch.diff(paths[4:], dim=1), dim=-1)
    assert torch.allclose(steps, torch.full_like(steps, 1.0), atol=1e-3)  # the turns keep the speed
    assert paths[4, -1, 1] > 1.0 + 5 and paths[5, -1, 1] < 1.0 - 5  # left (+yaw) and right
