"""Training that scales: streamed sample files, exact resume, data-parallel processes (torchrun, gloo), mixed
precision, the padding trim, the parallel and resumable export."""

from __future__ import annotations

import csv
import os
import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest
import torch
from torch import nn

from nuplan_te_planner.cli import main
from nuplan_te_planner.features import INPUT_NAMES
from nuplan_te_planner.model import GameFormer, GateConfig
from nuplan_te_planner.model.gameformer import trim_padding
from nuplan_te_planner.scenarios.families import generate
from nuplan_te_planner.training import (
    SampleFiles,
    SampleSet,
    TrainConfig,
    TrainingSample,
    epoch_draw,
    epoch_order,
    gameformer_loss,
    mirror_samples,
    sample_repeats,
    sample_token_counts,
    synth14_samples,
    train,
    write_samples,
)
from nuplan_te_planner.training.trainer import STATE_FILE, EpochBatches


@pytest.fixture(scope="module")
def sample_dir(tmp_path_factory):
    """12 samples of three scenario types (few and several agents, different lane counts)."""
    directory = tmp_path_factory.mktemp("scale_samples")
    for name, steps in (
        ("stopping_with_lead", [20, 60, 100, 140]),
        ("changing_lane", [20, 60, 100, 140]),
        ("near_multiple_vehicles", [20, 50, 80, 110]),
    ):
        write_samples(synth14_samples(generate(name, 1000), steps), str(directory))
    return str(directory)


def _weights(path):
    return torch.load(path, weights_only=True)


def _max_difference(a, b):
    return max((a[k].double() - b[k].double()).abs().max().item() for k in a if a[k].is_floating_point())


def test_the_epoch_order_is_a_seeded_permutation_and_batches_share_it():
    order = epoch_order(10, seed=3, epoch=2)
    assert sorted(order.tolist()) == list(range(10))
    assert torch.equal(order, epoch_order(10, seed=3, epoch=2))
    assert not torch.equal(order, epoch_order(10, seed=3, epoch=3))
    assert not torch.equal(order, epoch_order(10, seed=4, epoch=2))
    whole = list(EpochBatches(order, 4, steps=3))
    assert [len(b) for b in whole] == [4, 4, 2]
    shares = [list(EpochBatches(order, 4, steps=3, rank=r, world_size=2)) for r in range(2)]
    for step in range(3):
        assert shares[0][step] + shares[1][step] == whole[step]  # two shares make the global batch
    assert list(EpochBatches(order, 4, steps=3, start=2)) == whole[2:]
    assert len(list(EpochBatches(order, 4, steps=3, world_size=4))) == 2  # the last 2 samples: a share would be empty


def test_repeat_factors_draw_each_source_as_often_as_asked_in_every_epoch():
    names = [f"ngsim_{i}" for i in range(10)] + [f"nuscenes_{i}" for i in range(3)] + ["lane_change_1000_0020"]
    group, factors = sample_repeats(names, [("nuscenes_*", 3), ("ngsim_*", 0.5)])
    assert group.tolist() == [1] * 10 + [0] * 3 + [2] and factors == [3.0, 0.5, 1.0]
    draws = [epoch_draw(group, factors, seed=7, epoch=e) for e in (1, 2)]
    for draw in draws:
        counts = torch.bincount(draw, minlength=len(names)).tolist()
        assert counts[10:13] == [3, 3, 3] and counts[13] == 1  # every nuScenes sample 3 times, the other once
        assert sorted(counts[:10]) == [0] * 5 + [1] * 5  # a random half of NGSIM
        order = epoch_order(len(draw), 7, 1, draw=draw)
        assert sorted(order.tolist()) == sorted(draw.tolist())  # the order shuffles the epoch's draw
    assert not torch.equal(torch.sort(draws[0][:10])[0], torch.sort(draws[1][:10])[0])  # another half next epoch
    assert torch.equal(draws[0], epoch_draw(group, factors, seed=7, epoch=1))
    # the first matching pattern counts; one that earlier ones leave without a sample is a mistake
    assert sample_repeats(names, [("nuscenes_1", 5), ("n*", 2)])[0].tolist()[:13] == [1] * 11 + [0, 1]
    with pytest.raises(ValueError, match=r"\['nuscenes_\*'\] match no training sample"):
        sample_repeats(names, [("n*", 2), ("nuscenes_*", 0)])
    with pytest.raises(ValueError, match="match no training sample"):
        sample_repeats(names, [("waymo_*", 2)])
    with pytest.raises(ValueError, match="no training sample to draw"):
        sample_repeats(names[:10], [("ngsim_*", 0)])
    with pytest.raises(ValueError, match="finite and >= 0"):
        TrainConfig(repeats=(("ngsim_*", -1),))


def test_a_run_with_repeat_factors_takes_the_drawn_epoch_and_resumes_exactly(sample_dir, tmp_path, capsys):
    files = SampleFiles.from_directory(sample_dir, 10)
    # 4 changing_lane samples x 2, 4 near_multiple_vehicles x 0.5, 4 stopping_with_lead once: 14 per epoch
    config = TrainConfig(
        epochs=2,
        batch_size=4,
        learning_rate=1e-3,
        seed=2,
        dropout=0.0,
        repeats=(("changing_lane_*", 2), ("near_multiple_vehicles_*", 0.5)),
    )
    whole = train(files, None, str(tmp_path / "whole"), config, progress=False)
    assert whole.finished and whole.step == 2 * 4 and whole.samples == 2 * 14
    first = train(files, None, str(tmp_path / "pieces"), config, progress=False, stop_after_steps=5)
    assert not first.finished and first.step == 5
    rest = train(files, None, str(tmp_path / "pieces"), config, progress=False, resume=True)
    assert rest.finished and [log.train for log in rest.logs] == [log.train for log in whole.logs]
    assert (
        _max_difference(_weights(tmp_path / "whole" / "epoch_2.pth"), _weights(tmp_path / "pieces" / "epoch_2.pth"))
        == 0
    )
    with pytest.raises(ValueError, match="repeats="):  # another mix computes another run
        train(files, None, str(tmp_path / "pieces"), replace(config, epochs=3, repeats=()), progress=False, resume=True)
    # the command line: GLOB=FACTOR, a bad one refused with the form it takes
    run = str(tmp_path / "cli")
    args = [
        "train",
        "--train",
        sample_dir,
        "--out",
        run,
        "--epochs",
        "1",
        "--batch-size",
        "4",
        "--max-steps-per-epoch",
        "1",
    ]
    assert main([*args, "--repeat", "changing_lane_*=2", "--repeat", "near_multiple_vehicles_*=0"]) == 0
    assert "samples drawn per epoch: changing_lane_* 4 x 2, near_multiple_vehicles_* 4 x 0, others 4 x 1 = 12" in (
        capsys.readouterr().out
    )
    assert main([*args, "--repeat", "changing_lane_*"]) == 2
    assert "GLOB=FACTOR" in capsys.readouterr().err
    assert main([*args, "--repeat", "changing_lane_*=-1"]) == 2
    assert "finite and >= 0" in capsys.readouterr().err


def test_a_mirrored_run_resumes_exactly_and_mirrors_by_the_seed(sample_dir, tmp_path, capsys):
    files = SampleFiles.from_directory(sample_dir, 10)
    config = TrainConfig(epochs=2, batch_size=4, learning_rate=1e-3, seed=5, dropout=0.0, mirrors=(("*", 0.5),))
    whole = train(files, None, str(tmp_path / "whole"), config, progress=False)
    first = train(files, None, str(tmp_path / "pieces"), config, progress=False, stop_after_steps=4)
    assert not first.finished
    rest = train(files, None, str(tmp_path / "pieces"), config, progress=False, resume=True)
    assert rest.finished and [log.train for log in rest.logs] == [log.train for log in whole.logs]
    last = "epoch_2.pth"
    assert _max_difference(_weights(tmp_path / "whole" / last), _weights(tmp_path / "pieces" / last)) == 0
    plain = train(files, None, str(tmp_path / "plain"), replace(config, mirrors=()), progress=False)
    assert plain.finished
    assert _max_difference(_weights(tmp_path / "whole" / last), _weights(tmp_path / "plain" / last)) > 0
    with pytest.raises(ValueError, match="mirrors="):  # mirroring changes what the run computes
        train(files, None, str(tmp_path / "plain"), replace(config, epochs=3), progress=False, resume=True)
    with pytest.raises(ValueError, match=r"mirror probabilities must lie in \[0, 1\]"):
        TrainConfig(mirrors=(("*", 1.5),))
    with pytest.raises(ValueError, match=r"mirror patterns \['waymo_\*'\] match no training sample"):
        train(files, None, str(tmp_path / "typo"), replace(config, mirrors=(("waymo_*", 1.0),)), progress=False)
    # only the samples a pattern names are mirrored: a run mirroring every changing_lane sample and nothing else
    # equals one whose changing_lane files were mirrored on disk
    only = replace(config, epochs=1, mirrors=(("changing_lane_*", 1.0),))
    train(files, None, str(tmp_path / "only"), only, progress=False)
    flipped_dir = tmp_path / "flipped_files"
    flipped_dir.mkdir()
    for index, name in enumerate(files.names):
        arrays = {k: v[None] for k, v in files[index].items()}
        if name.startswith("changing_lane_"):
            arrays = mirror_samples(arrays, torch.tensor([True]))
        write_samples([TrainingSample(name, {k: v[0].numpy() for k, v in arrays.items()})], str(flipped_dir))
    flipped = SampleFiles.from_directory(str(flipped_dir), 10)
    assert flipped.names == files.names
    train(flipped, None, str(tmp_path / "on_disk"), replace(only, mirrors=()), progress=False)
    difference = _max_difference(
        _weights(tmp_path / "only" / "epoch_1.pth"), _weights(tmp_path / "on_disk" / "epoch_1.pth")
    )
    assert difference == 0
    # the command line: [GLOB=]P
    args = ["train", "--train", sample_dir, "--epochs", "1", "--batch-size", "4", "--max-steps-per-epoch", "1"]
    assert main([*args, "--out", str(tmp_path / "cli"), "--mirror", "changing_lane_*=0.5", "--mirror", "1"]) == 0
    saved = torch.load(tmp_path / "cli" / STATE_FILE, weights_only=False)["config"]
    assert tuple(map(tuple, saved["mirrors"])) == (("changing_lane_*", 0.5), ("*", 1.0))
    capsys.readouterr()
    assert main([*args, "--out", str(tmp_path / "bad"), "--mirror", "changing_lane_*=often"]) == 2
    assert "--mirror takes [GLOB=]P" in capsys.readouterr().err
    assert main([*args, "--out", str(tmp_path / "bad"), "--mirror", "2"]) == 2
    assert "mirror probabilities must lie in [0, 1]" in capsys.readouterr().err


def test_bucketed_orders_put_samples_of_similar_size_together(sample_dir):
    sizes = torch.tensor([5, 90, 7, 88, 6, 91, 8, 85, 40, 41, 3])
    order = epoch_order(11, seed=1, epoch=1, sample_sizes=sizes, batch_size=2, bucket_batches=4)
    assert sorted(order.tolist()) == list(range(11))
    assert torch.equal(order, epoch_order(11, seed=1, epoch=1, sample_sizes=sizes, batch_size=2, bucket_batches=4))
    window = order[:8]  # the first window: 4 batches of 2 from 8 samples, each batch two neighbours in size
    pairs = sorted(sorted(sizes[window[i : i + 2]].tolist()) for i in range(0, 8, 2))
    ranked = sorted(sizes[window].tolist())
    assert pairs == [ranked[i : i + 2] for i in range(0, 8, 2)]
    rest = sizes[order[8:]]  # the last window, 3 samples: a full batch of its 2 smallest, then the partial one
    assert len(rest) == 3 and rest[2] == rest.max()
    files = SampleFiles.from_directory(sample_dir, 10)
    counts = sample_token_counts(files)
    stacked = SampleSet.from_directory(sample_dir, 10)
    assert torch.equal(counts, sample_token_counts(stacked)) and len(counts) == 12
    one = trim_padding({k: files[0][k][None] for k in INPUT_NAMES}, 0)
    lanes, crosswalks = one["map_lanes"], one["map_crosswalks"]
    assert counts[0] <= one["neighbor_agents_past"].shape[1] + 5 * lanes.shape[1] + 3 * crosswalks.shape[1]


def test_streamed_files_give_the_in_memory_sets_losses_and_a_plain_loops_weights(sample_dir, tmp_path):
    config = TrainConfig(epochs=2, batch_size=4, learning_rate=1e-3, lr_milestones=(1,), seed=5, dropout=0.0)
    memory = train(SampleSet.from_directory(sample_dir, 10), None, str(tmp_path / "m"), config, progress=False)
    files = SampleFiles.from_directory(sample_dir, 10)
    streamed = train(files, None, str(tmp_path / "s"), config, progress=False)
    assert [log.train for log in memory.logs] == [log.train for log in streamed.logs]
    assert _max_difference(_weights(tmp_path / "m" / "epoch_2.pth"), _weights(tmp_path / "s" / "epoch_2.pth")) == 0

    # the same steps written out by hand: fresh weights from the seed, AdamW, the epoch orders, the clip, the decay
    torch.manual_seed(config.seed)
    model = GameFormer()
    model.train()
    for module in model.modules():
        if isinstance(module, nn.Dropout):
            module.p = 0.0
        elif isinstance(module, nn.MultiheadAttention):
            module.dropout = 0.0
    optimizer = torch.optim.AdamW(model.parameters(), lr=1e-3, weight_decay=0.01)
    losses = []
    for epoch in (1, 2):
        order = epoch_order(len(files), config.seed, epoch)
        for start in range(0, len(files), 4):
            batch = {k: torch.stack([files[int(i)][k] for i in order[start : start + 4]]) for k in files[0]}
            outputs, plan = model({k: batch[k] for k in INPUT_NAMES})
            terms, _ = gameformer_loss(outputs, plan, batch["ego_agent_future"], batch["neighbor_agents_future"])
            optimizer.zero_grad()
            terms.total.backward()
            nn.utils.clip_grad_norm_(model.parameters(), 5.0)
            optimizer.step()
            losses.append(terms.total.item())
        for group in optimizer.param_groups:
            group["lr"] *= 0.5
    assert streamed.logs[0].train["loss"] == pytest.approx(np.mean(losses[:3]), abs=1e-4)
    assert _max_difference(model.state_dict(), _weights(tmp_path / "s" / "epoch_2.pth")) < 1e-6


def test_a_run_stopped_and_resumed_ends_where_an_uninterrupted_one_does(sample_dir, tmp_path):
    files = SampleFiles.from_directory(sample_dir, 10)
    # dropout on: the resumed run must continue the RNG stream too
    config = TrainConfig(
        epochs=2,
        batch_size=4,
        learning_rate=1e-3,
        lr_milestones=(1,),
        warmup_steps=3,
        seed=1,
        workers=1,
        validate_every_steps=2,
        bucket_batches=2,
    )
    whole = train(files, files, str(tmp_path / "whole"), config, progress=False)
    first = train(files, files, str(tmp_path / "pieces"), config, progress=False, stop_after_steps=4)
    assert not first.finished and first.step == 4 and len(first.logs) == 1  # stopped in epoch 2
    assert os.path.isfile(tmp_path / "pieces" / STATE_FILE)
    rest = train(files, files, str(tmp_path / "pieces"), config, progress=False, resume=True)
    assert rest.finished and rest.step == whole.step == 6
    assert [(log.train, log.valid) for log in rest.logs] == [(log.train, log.valid) for log in whole.logs]
    for name in ("epoch_2.pth", "best.pth"):
        assert _max_difference(_weights(tmp_path / "whole" / name), _weights(tmp_path / "pieces" / name)) == 0
    for name in ("curve.csv", "train_log.csv"):
        with open(tmp_path / "whole" / name) as a, open(tmp_path / "pieces" / name) as b:
            drop = {"seconds"}
            rows_a = [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(a)]
            rows_b = [{k: v for k, v in r.items() if k not in drop} for r in csv.DictReader(b)]
        assert rows_a == rows_b and len(rows_a) == (3 if name == "curve.csv" else 2)


def test_resume_refuses_other_settings_or_data_and_a_missing_state(sample_dir, tmp_path):
    files = SampleFiles.from_directory(sample_dir, 10)
    config = TrainConfig(epochs=1, batch_size=6, seed=0)
    train(files, None, str(tmp_path), config, progress=False, stop_after_steps=1)
    with pytest.raises(ValueError, match="learning_rate=0.0001"):
        train(
            files,
            None,
            str(tmp_path),
            TrainConfig(epochs=1, batch_size=6, seed=0, learning_rate=1e-3),
            progress=False,
            resume=True,
        )
    with pytest.raises(ValueError, match="not the one the run was started with"):
        train(SampleFiles(files.paths[:-1], 10), None, str(tmp_path), config, progress=False, resume=True)
    with pytest.raises(FileNotFoundError, match="no training state"):
        train(files, None, str(tmp_path / "nothing"), config, progress=False, resume=True)
    with pytest.raises(ValueError, match="lr_milestones"):  # a decay after epoch 0 would rewrite the steps taken
        train(
            files,
            None,
            str(tmp_path),
            TrainConfig(epochs=1, batch_size=6, seed=0, lr_milestones=(0,)),
            progress=False,
            resume=True,
        )
    extended = train(
        files,
        None,
        str(tmp_path),
        TrainConfig(epochs=2, batch_size=6, seed=0, lr_milestones=(1,)),
        progress=False,
        resume=True,
    )  # more epochs and a decay after the first: allowed
    assert extended.finished and [log.epoch for log in extended.logs] == [1, 2]
    # at an epoch boundary the next epoch may get a new rate: its steps are still to come
    third = TrainConfig(epochs=3, batch_size=6, seed=0, lr_milestones=(1, 2))
    assert [log.epoch for log in train(files, None, str(tmp_path), third, progress=False, resume=True).logs] == [
        1,
        2,
        3,
    ]


def test_the_cli_stops_after_max_minutes_and_resumes_from_the_run_directory(sample_dir, tmp_path, capsys):
    run = str(tmp_path / "run")
    args = ["train", "--train", sample_dir, "--out", run, "--epochs", "1", "--batch-size", "4", "--quiet"]
    assert main([*args, "--max-minutes", "0"]) == 0  # stops after its first step
    assert "continue with: te-planner train --resume" in capsys.readouterr().out
    assert main(["train", "--resume", run, "--quiet"]) == 0
    out = capsys.readouterr().out
    assert "best epoch 1" in out
    with open(os.path.join(run, "train_log.csv")) as f:
        assert [row["step"] for row in csv.DictReader(f)] == ["3"]
    assert main(["train", "--resume", str(tmp_path / "none")]) == 2


@pytest.fixture(scope="module")
def sample_dir_64(tmp_path_factory):
    directory = tmp_path_factory.mktemp("scale_samples_64")
    for name in ("stopping_with_lead", "changing_lane", "near_multiple_vehicles", "starting_left_turn"):
        write_samples(synth14_samples(generate(name, 1001), range(20, 180, 10)), str(directory))
    return str(directory)


def test_two_data_parallel_processes_end_with_the_weights_of_one_process(sample_dir_64, tmp_path):
    """torchrun, 2 CPU processes (gloo) taking 2 x 16 of each global batch of 32, 2 steps, against 1 process (half
    of the samples mirrored)."""
    common = [
        "--train",
        sample_dir_64,
        "--epochs",
        "1",
        "--batch-size",
        "32",
        "--lr",
        "1e-3",
        "--seed",
        "2",
        "--dropout",
        "0",
        "--bucket-batches",  # both processes compute the sample sizes of a fresh run directory; the main one keeps them
        "2",
        "--mirror",  # each process mirrors its share of the global batch's draw
        "0.5",
        "--quiet",
    ]
    one, two = str(tmp_path / "one"), str(tmp_path / "two")
    threads = torch.get_num_threads()
    try:  # one thread, as each of the two processes: the same summation order within a process
        assert main(["train", "--out", one, "--threads", "1", *common]) == 0
    finally:
        torch.set_num_threads(threads)
    command = [
        sys.executable,
        "-m",
        "torch.distributed.run",
        "--standalone",
        "--nproc_per_node",
        "2",
        "-m",
        "nuplan_te_planner.cli",
        "train",
        "--out",
        two,
        "--threads",
        "1",
        *common,
    ]
    done = subprocess.run(
        command, env={**os.environ, "OMP_NUM_THREADS": "1"}, capture_output=True, text=True, timeout=900
    )
    assert done.returncode == 0, done.stderr[-3000:]
    with open(os.path.join(one, "train_log.csv")) as f, open(os.path.join(two, "train_log.csv")) as g:
        row_one, row_two = next(csv.DictReader(f)), next(csv.DictReader(g))
    assert row_two["samples"] == row_one["samples"] == "64" and row_two["step"] == "2"
    for key in ("train_loss", "train_planner_ade", "train_predictor_ade"):
        assert float(row_two[key]) == pytest.approx(float(row_one[key]), rel=1e-5), key
    a, b = _weights(os.path.join(one, "epoch_1.pth")), _weights(os.path.join(two, "epoch_1.pth"))
    difference = torch.cat([(a[k].double() - b[k].double()).abs().flatten() for k in a if a[k].is_floating_point()])
    # Tolerance: the gradients agree to float rounding (the two processes sum the batch in another order), and so
    # do the weights, but for the few elements whose gradient is within a few times Adam's eps (1e-8) of zero:
    # there Adam's early steps, about lr * g / (|g| + eps), turn that rounding into moves of up to lr. Measured on
    # one step: 0.02% of the 10M weights beyond 1e-6, none beyond 0.41 lr; on these two steps 0.2-0.3% (2026-12-17).
    assert (difference > 1e-6).double().mean() < 1e-2
    assert difference.max() < 2e-3  # two steps of at most lr each


def test_two_processes_saving_the_same_file_at_once_both_succeed(tmp_path, monkeypatch):
    """Data-parallel processes may save the same file (a fresh run's sample sizes): another process's whole save
    between this one's write and rename must not take this one's temporary file away (it did, with one temporary
    name for all: ``FileNotFoundError`` on ``sample_sizes.pt.partial``)."""
    from nuplan_te_planner.training.trainer import _save_atomic

    path = str(tmp_path / "sample_sizes.pt")
    sizes = {"sizes": torch.arange(3)}
    pid, rename = os.getpid(), os.replace
    interleaved = []

    def rename_after_the_other_process_saved(src, dst):
        if not interleaved:
            interleaved.append(src)
            monkeypatch.setattr(os, "getpid", lambda: pid + 1)
            _save_atomic(sizes, path)  # the other process: write, rename
            monkeypatch.setattr(os, "getpid", lambda: pid)
        rename(src, dst)

    monkeypatch.setattr(os, "replace", rename_after_the_other_process_saved)
    _save_atomic(sizes, path)
    assert interleaved and torch.equal(torch.load(path, weights_only=True)["sizes"], torch.arange(3))
    assert sorted(os.listdir(tmp_path)) == ["sample_sizes.pt"]


@pytest.mark.parametrize("precision", ["bf16", "fp16"])
def test_mixed_precision_trains_on_the_cpu(sample_dir, tmp_path, precision):
    files = SampleFiles.from_directory(sample_dir, 10)
    config = TrainConfig(epochs=1, batch_size=6, learning_rate=1e-3, seed=0, precision=precision)
    result = train(files, files, str(tmp_path), config, progress=False)
    assert np.isfinite(result.logs[0].train["loss"]) and np.isfinite(result.logs[0].valid["loss"])
    before = GameFormer()
    after = _weights(tmp_path / "epoch_1.pth")
    assert after["encoder.ego_encoder.motion.weight_ih_l0"].dtype == torch.float32  # state dicts stay float32
    assert set(after) == set(before.state_dict())


def test_the_padding_trim_changes_no_output(sample_dir):
    files = SampleFiles.from_directory(sample_dir, 10)
    batches = {
        "few agents and lanes": [files[i] for i in range(4)],  # stopping_with_lead
        "every kind": [files[i] for i in range(0, 12, 3)],
    }
    # fully populated: every neighbour, lane, crosswalk and route slot real
    full = {k: v.clone() for k, v in files[8].items()}
    for name, column in (("neighbor_agents_past", 0), ("map_lanes", 0), ("map_crosswalks", 0), ("route_lanes", 0)):
        x = full[name]
        x[..., column] = torch.where(x[..., column] == 0, torch.full_like(x[..., column], 3.0), x[..., column])
    batches["fully populated"] = [full]
    torch.manual_seed(0)
    for gate in (None, GateConfig(thresholds=(30.0, 28.0)), GateConfig(thresholds=(1e9, -1.0))):
        trimmed = GameFormer(gate=gate).eval()
        padded = GameFormer(gate=gate, trim_padding=False).eval()
        padded.load_state_dict(trimmed.state_dict())
        for name, samples in batches.items():
            inputs = {k: torch.stack([s[k] for s in samples]) for k in INPUT_NAMES}
            cut = trim_padding(inputs, trimmed.neighbors)
            if name == "few agents and lanes":
                assert cut["map_lanes"].shape[1] < 40 and cut["neighbor_agents_past"].shape[1] == 10
            if name == "fully populated":
                assert all(cut[k].shape == inputs[k].shape for k in INPUT_NAMES)
            with torch.no_grad():
                (got, got_plan), (want, want_plan) = trimmed(inputs), padded(inputs)
            assert set(got) == set(want)
            for key in want:
                if not want[key].is_floating_point():  # who is real, who was decoded, agent-decodes: exactly
                    assert torch.equal(got[key], want[key]), f"{name}: {key}"
                elif key.endswith("_entropy"):  # a ratio of small spreads (random weights): relative rounding
                    torch.testing.assert_close(got[key], want[key], rtol=1e-4, atol=1e-6, msg=f"{name}: {key}")
                else:  # metres, logits, controls
                    torch.testing.assert_close(got[key], want[key], rtol=0, atol=1e-5, msg=f"{name}: {key}")
            # the plan integrates the controls (compared above, plan_controls) over 8 s: a 1e-7 heading rounding
            # becomes ~1e-5 of the ~80 m driven by random weights
            torch.testing.assert_close(got_plan, want_plan, rtol=1e-5, atol=1e-4)


def test_the_dataset_export_runs_in_processes_and_skips_written_files(tmp_path, capsys):
    out = str(tmp_path / "data")
    args = [
        "dataset",
        "--out",
        out,
        "--types",
        "changing_lane",
        "stopping_with_lead",
        "--seeds",
        "1000",
        "2",
        "--stride",
        "80",
        "--workers",
        "2",
    ]
    assert main(args) == 0
    assert "12 samples written" in capsys.readouterr().out
    files = sorted(os.listdir(out))
    assert len(files) == 12 and all(f.endswith(".npz") for f in files)
    first = os.path.join(out, files[0])
    stamp = os.stat(first).st_mtime_ns
    os.remove(os.path.join(out, files[-1]))
    assert main(args) == 0
    assert "1 samples written, 11 already there" in capsys.readouterr().out
    assert os.stat(first).st_mtime_ns == stamp  # not written again
    single = str(tmp_path / "single")
    assert main([*args[:2], single, *args[3:-2]]) == 0  # one process: the same files, the same content
    assert sorted(os.listdir(single)) == sorted(os.listdir(out))
    with np.load(first) as a, np.load(os.path.join(single, files[0])) as b:
        assert all(np.array_equal(a[k], b[k]) for k in a.files)


def test_sigterm_stops_a_run_at_a_step_with_its_state_saved(sample_dir, tmp_path):
    import signal
    import time

    run = tmp_path / "run"
    command = [
        sys.executable,
        "-m",
        "nuplan_te_planner.cli",
        "train",
        "--train",
        sample_dir,
        "--out",
        str(run),
        "--epochs",
        "1000",
        "--batch-size",
        "4",
        "--checkpoint-every-steps",
        "1",
        "--threads",
        "1",
    ]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 300
    while not (run / STATE_FILE).exists() and time.monotonic() < deadline and process.poll() is None:
        time.sleep(0.2)
    process.send_signal(signal.SIGTERM)
    out, err = process.communicate(timeout=300)
    assert process.returncode == 0, err[-2000:]
    assert "continue with: te-planner train --resume" in out
    state = torch.load(run / STATE_FILE, weights_only=False)
    assert state["progress"]["step"] >= 1 and state["progress"]["epoch"] < 1000


def test_a_log_row_with_a_new_column_widens_the_csv(tmp_path):
    from nuplan_te_planner.training.trainer import _append_csv

    path = str(tmp_path / "curve.csv")
    _append_csv(path, {"step": 1, "loss": 2.0})
    _append_csv(path, {"step": 2, "loss": 1.5, "miss_rate": 0.5})  # a metric a later trainer version added
    _append_csv(path, {"step": 3, "loss": 1.0})
    with open(path) as f:
        rows = list(csv.DictReader(f))
    assert [r["step"] for r in rows] == ["1", "2", "3"]
    assert [r["miss_rate"] for r in rows] == ["", "0.5", ""] and rows[2]["loss"] == "1.0"
