"""``te-planner``: simulate the built-in Synth14 suite or recorded logs and draw runs (devkit-free).

te-planner simulate --suite synth14 --challenge all --planner te_planner --scenarios-per-type 1 --seed 0 --out DIR
te-planner simulate --suite reallogs --data DIR [DIR ...] --planner te_planner --preset synth14 --out DIR
te-planner render --type waiting_for_pedestrian_to_cross --seed 0 --out DIR [--gif]
te-planner render --data LOG_FILE [--index K] --out DIR   (a recorded-log scenario)
te-planner nuplan --challenge all --planner te_gameformer --out DIR [HYDRA_OVERRIDE ...]   (needs nuplan-devkit)
te-planner nuplan --scenario-builder reallogs --data DIR --planner te_gameformer_synth14 --out DIR   (recorded logs)
te-planner crosscheck DIR [--planner NAME]   (our metrics on nuPlan's own simulation logs, next to nuPlan's scores)
te-planner submission-check --challenge all --seed 0 --out DIR   (the leaderboard's gRPC path beside in-process)
te-planner dataset --out DIR [--seeds 1000 30] [--stride 5]   (Synth14 training samples, GameFormer-Planner's layout)
te-planner dataset --source reallogs --data DIR [DIR ...] --out DIR [--test-groups G ...]   (samples of recorded logs)
te-planner nuplan-dataset --scenario-builder nuplan --scenario-filter F --out DIR [OVERRIDE ...]   (needs the devkit)
te-planner calibrate --checkpoint C --samples DIR --fractions 0.3 0.3   (TE thresholds for a checkpoint)
te-planner train --train DIR [--valid DIR] --out DIR [--epochs 20] ...   (GameFormer by imitation; state dicts)
te-planner train --resume RUN_DIR [--max-minutes M]   (continue a stopped run exactly)
te-planner export-checkpoint RUN_DIR/best.pth checkpoints/NAME.pth   (float16 + sha256, as checkpoints/ ships one)
"""

from __future__ import annotations

import argparse
import dataclasses
import logging
import sys
from typing import List, Optional, Tuple

from nuplan_te_planner.model.modules import MOTION_PRIORS
from nuplan_te_planner.model.precision import INFERENCE_PRECISIONS, TRAINING_PRECISIONS
from nuplan_te_planner.runner.planners import PLANNERS
from nuplan_te_planner.runner.simulation import CHALLENGES

CHECKPOINT_HELP = (
    "a GameFormer-Planner state dict (default: $TE_GAMEFORMER_CHECKPOINT, else the shipped Synth14 checkpoint; "
    "'random': random weights, for smoke runs)"
)


DEVICE_HELP = "the model's torch device: cpu, cuda, cuda:N (the scorer runs on the CPU)"
THRESHOLDS_HELP = (
    "TE gate: T0,T1 (e.g. the paper's 30,28), 'synth14' (calibrated for the shipped checkpoint on Synth14), "
    "'reallogs' (the same checkpoint on recorded-log frames) or none"
)


def _thresholds(text: str):
    if text.lower() in ("none", "off"):
        return None
    if text.lower() == "synth14":
        from nuplan_te_planner.model.checkpoint import SHIPPED_CHECKPOINT_THRESHOLDS

        return SHIPPED_CHECKPOINT_THRESHOLDS
    if text.lower() == "reallogs":
        from nuplan_te_planner.model.checkpoint import SHIPPED_CHECKPOINT_REALLOG_THRESHOLDS

        return SHIPPED_CHECKPOINT_REALLOG_THRESHOLDS
    return _floats(text)


def _floats(text: str) -> Tuple[float, ...]:
    """``"3,1,1"`` -> ``(3.0, 1.0, 1.0)``."""
    return tuple(float(v) for v in text.split(","))


def _planner_spec(args: argparse.Namespace):
    """The planner of ``simulate`` / ``render``: ``--preset``'s options (none: :class:`PlannerSpec`'s defaults), each
    overridden by the option given on the command line."""
    from nuplan_te_planner.runner.suite import PlannerSpec

    options = {}
    if args.preset == "synth14":
        from nuplan_te_planner.planner import SHIPPED_CHECKPOINT_OPTIONS

        options.update(SHIPPED_CHECKPOINT_OPTIONS)
    elif args.preset == "reallogs":
        from nuplan_te_planner.planner import SHIPPED_CHECKPOINT_REALLOG_OPTIONS

        options.update(SHIPPED_CHECKPOINT_REALLOG_OPTIONS)
    for name in PLANNER_OPTIONS:
        if hasattr(args, name):  # given on the command line (the options' default is argparse.SUPPRESS)
            options[name] = getattr(args, name)
    return PlannerSpec(getattr(args, "planner", "te_planner"), args.checkpoint, device=args.device, **options)


def _seeds(text: str) -> List[int]:
    """``"2-11"``, ``"0,1"`` or ``"2-5,9"`` -> the seeds, in order."""
    seeds: List[int] = []
    try:
        for part in text.split(","):
            first, _, last = part.strip().partition("-")
            seeds.extend(range(int(first), int(last or first) + 1))
    except ValueError as error:
        raise argparse.ArgumentTypeError(f"seeds must look like 2-11 or 0,1 or 2-5,9, got {text!r}") from error
    if not seeds:
        raise argparse.ArgumentTypeError(f"no seed in {text!r}")
    return list(dict.fromkeys(seeds))


def _seed_text(seeds: List[int]) -> str:
    contiguous = seeds == list(range(seeds[0], seeds[0] + len(seeds)))
    return f"{seeds[0]}-{seeds[-1]}" if contiguous and len(seeds) > 1 else ",".join(map(str, seeds))


def _simulate(args: argparse.Namespace) -> int:
    import os

    from nuplan_te_planner.runner.suite import run_suite, runtime_rows, write_results

    challenges = list(CHALLENGES) if args.challenge == "all" else [args.challenge]
    spec = _planner_spec(args)
    reallog_scenarios, skipped, window = None, [], None
    if args.suite == "reallogs":
        from nuplan_te_planner.reallogs import WindowConfig, load_suite

        if not args.data:
            raise SystemExit("--suite reallogs needs --data DIR [DIR ...] (folders are searched recursively)")
        window = WindowConfig(egos_per_log=args.egos_per_log)
        reallog_scenarios, skipped = load_suite(args.data, window)
        for skip in skipped:
            print(f"skipped {skip.path}: {skip.reason}")
        if not reallog_scenarios:
            raise SystemExit(f"no scenario in {' '.join(args.data)} ({len(skipped)} files or egos skipped)")
    results = run_suite(
        spec,
        challenges,
        args.scenarios_per_type,
        args.seed,
        args.types,
        args.workers,
        progress=not args.quiet,
        reallog_scenarios=reallog_scenarios,
        reallog_window=window,
        seeds=args.seeds,
    )
    table = write_results(results, args.out, per_file=args.suite == "reallogs", skipped=skipped)
    if args.suite == "reallogs":
        print(f"\n{args.planner} on {len(reallog_scenarios)} recorded-log scenarios; scores x100, per source\n")
    elif args.seeds is not None:
        print(f"\n{args.planner} on {args.suite}, seeds {_seed_text(args.seeds)}, one per type and seed; scores x100\n")
    else:
        print(f"\n{args.planner} on {args.suite} ({args.scenarios_per_type} per type, seed {args.seed}); scores x100\n")
    print(table)
    if args.suite == "synth14" and os.path.isfile(os.path.join(args.out, "leaderboard_seeds.md")):
        for name, title in (("leaderboard_seeds", "per seed"), ("worst", "the worst scenario per type")):
            with open(os.path.join(args.out, f"{name}.md")) as f:
                print(f"\n{title}\n\n{f.read().rstrip()}")
    for row in runtime_rows(results):
        print(
            f"\n{row['challenge']}: {row['planner_calls']} planner calls, median {row['median_ms']} ms, "
            f"p90 {row['p90_ms']} ms, failures {row['planner_failures']}",
            end="",
        )
    print(f"\n\nwritten to {args.out}/ (leaderboard.csv, leaderboard.md, metrics_<challenge>.csv, runtime.csv)")
    return 0


def _render(args: argparse.Namespace) -> int:
    from nuplan_te_planner.scenarios.families import generate
    from nuplan_te_planner.viz.bev import record_run, render

    if args.data:
        from nuplan_te_planner.reallogs import WindowConfig, log_scenarios

        scenarios, skipped = log_scenarios(args.data, WindowConfig(egos_per_log=args.index + 1))
        if len(scenarios) <= args.index:
            reasons = "; ".join(s.reason for s in skipped) or f"it has {len(scenarios)} scenarios"
            raise SystemExit(f"{args.data}: no scenario {args.index} ({reasons})")
        scenario = scenarios[args.index]
    elif args.type:
        scenario = generate(args.type, args.seed)
    else:
        raise SystemExit("render needs --type (a Synth14 scenario type) or --data (a recorded log file)")
    planner = _planner_spec(args).build()
    recorded = record_run(scenario, planner, args.challenge)
    for path in render(recorded, args.out, every_s=args.every, gif=args.gif):
        print(path)
    return 0


def _open_loop_future(args: argparse.Namespace) -> List[str]:
    """nuPlan's open-loop metrics compare 8 s of the expert after the last sampled frame: recorded-log windows of
    ``open_loop_boxes`` must have it (unless the user set ``min_future_s`` himself)."""
    if args.scenario_builder != "reallogs" or any("min_future_s" in o for o in args.overrides):
        return []
    return ["scenario_builder.min_future_s=8.0"]


def _nuplan(args: argparse.Namespace) -> int:
    """nuPlan's run_simulation with this package's configs, one call per challenge (outputs under <out>/<challenge>:
    nuPlan's aggregator only scores metric files whose path names the challenge)."""
    import os
    import shlex
    import subprocess

    from nuplan_te_planner.devkit.simulation import simulation_command

    challenges = list(CHALLENGES) if args.challenge == "all" else [args.challenge]
    env = dict(os.environ)
    if args.scenario_builder in ("synth14", "reallogs"):
        env["NUPLAN_SIMULATION_ALLOW_ANY_BUILDER"] = "1"  # nuPlan refuses other builders without it
    scenario_filter = args.scenario_filter
    if scenario_filter is None:
        scenario_filter = "reallogs" if args.scenario_builder == "reallogs" else "synth14"
    overrides = list(args.overrides)
    if args.data:
        if args.scenario_builder != "reallogs":
            raise SystemExit("--data is for --scenario-builder reallogs")
        overrides.append(f"scenario_builder.data_root='{','.join(os.path.abspath(p) for p in args.data)}'")
    status = 0
    for challenge in challenges:
        command = simulation_command(
            challenge,
            planner=args.planner,
            output_dir=os.path.abspath(os.path.join(args.out, challenge)),
            scenario_builder=args.scenario_builder,
            scenario_filter=scenario_filter,
            overrides=overrides + (_open_loop_future(args) if challenge == "open_loop_boxes" else []),
        )
        print(" ".join(shlex.quote(part) for part in command), flush=True)
        if not args.dry_run:
            status = subprocess.run(command, env=env).returncode or status
    return status


def _crosscheck(args: argparse.Namespace) -> int:
    from nuplan_te_planner.devkit.crosscheck import crosscheck

    rows = crosscheck(args.run_dir, args.planner)
    print("| challenge | planner | scenario | ours x100 | nuPlan x100 | metrics that differ (ours vs nuPlan) |")
    print("| --- | --- | --- | ---: | ---: | --- |")
    for row in rows:
        differing = ", ".join(f"{k} {v}" for k, v in row.differing.items()) or "none"
        print(
            f"| {row.challenge} | {row.planner} | {row.scenario} | {100 * row.ours:.2f} | {100 * row.nuplan:.2f} "
            f"| {differing} |"
        )
    worst = max((abs(r.ours - r.nuplan) for r in rows), default=0.0)
    print(f"\n{len(rows)} scenarios; largest score difference {100 * worst:.3f} (x100)")
    return 0


def _submission_check(args: argparse.Namespace) -> int:
    from nuplan_te_planner.devkit.submission_check import check_passed, format_report, submission_check

    challenges = list(CHALLENGES) if args.challenge == "all" else [args.challenge]
    result = submission_check(
        args.out,
        args.planner,
        challenges,
        seed=args.seed,
        scenario_types=args.types,
        step_timeout_s=args.step_timeout,
        torch_threads=args.torch_threads,
    )
    report = format_report(result, args.planner)
    print(report)
    with open(f"{args.out}/submission_check.md", "w") as handle:
        handle.write(report + "\n")
    return 0 if check_passed(result) else 1


def _dataset(args: argparse.Namespace) -> int:
    if args.source == "reallogs":
        return _reallog_dataset(args)
    if args.data:
        raise ValueError("--data is for --source reallogs (Synth14 samples are generated from --seeds)")
    from nuplan_te_planner.scenarios.families import FAMILIES
    from nuplan_te_planner.training.samples import export_synth14

    names = sorted(FAMILIES) if args.types is None else list(args.types)
    unknown = set(names) - set(FAMILIES)
    if unknown:
        raise KeyError(f"unknown scenario types {sorted(unknown)}; known: {sorted(FAMILIES)}")
    first, count = args.seeds
    done = export_synth14(names, range(first, first + count), args.out, args.stride, args.workers, not args.quiet)
    print(
        f"{done.written} samples written, {done.existing} already there ({len(names)} types x seeds "
        f"{first}..{first + count - 1}, every {args.stride} steps) in {args.out}"
    )
    return 0


def _reallog_dataset(args: argparse.Namespace) -> int:
    import os

    from nuplan_te_planner.training.reallog_samples import (
        RealLogSampleConfig,
        SplitRule,
        export_reallogs,
        export_table,
    )

    if not args.data:
        raise ValueError("te-planner dataset --source reallogs needs --data DIR [DIR ...] (log files or folders)")
    rule = SplitRule(
        valid_groups=tuple(args.valid_groups),
        test_groups=tuple(args.test_groups),
        train_groups=tuple(args.train_groups),
        valid_share=args.valid_share,
        test_share=args.test_share,
    )
    config = RealLogSampleConfig(stride=args.stride, min_future_steps=args.min_future_steps)
    results = export_reallogs(args.data, args.out, config, rule, args.workers)
    print(export_table(results))
    splits = {}
    for r in results:
        if r.group:
            splits.setdefault(r.split, set()).add(r.group)
    for split in ("train", "valid", "test"):
        print(f"{split}: {', '.join(sorted(splits.get(split, ()))) or '-'}")
    for r in results:
        for note in r.notes:
            print(f"note: {os.path.basename(r.path)}: {note}")
    print(f"samples in {args.out}/{{train,valid,test}}, one row each in {args.out}/samples.csv")
    return 0


def _nuplan_dataset(args: argparse.Namespace) -> int:
    from nuplan_te_planner.devkit.training_data import export_scenarios, scenarios_from_config

    scenarios, worker = scenarios_from_config(args.scenario_builder, args.scenario_filter, args.out, args.overrides)
    summary = export_scenarios(scenarios, args.out, args.stride, worker)
    print(
        f"{summary.samples} samples written, {summary.existing} already there, from "
        f"{summary.scenarios - len(summary.skipped)} of {summary.scenarios} scenarios "
        f"(every {args.stride} iterations) in {args.out}"
        + (f"; skipped (too little future logged): {', '.join(summary.skipped)}" if summary.skipped else "")
    )
    return 0


def _glob_value(text: str, default_glob: Optional[str], usage: str) -> Tuple[str, float]:
    """``GLOB=VALUE`` (or ``VALUE`` alone where ``default_glob`` is given) of a training option -> (glob, value);
    :class:`TrainConfig` checks the value's range. ``usage`` is the message for text of another form."""
    pattern, sep, number = text.rpartition("=")
    try:
        value = float(number) if (sep and pattern) or (not sep and default_glob is not None) else None
    except ValueError:  # not a number: the same message as a missing "="
        value = None
    if value is None:
        raise ValueError(f"{usage}, got {text!r}")
    return (pattern if sep else default_glob), value


def _repeat_pattern(text: str) -> Tuple[str, float]:
    """``GLOB=FACTOR`` of ``te-planner train --repeat`` -> (glob, factor)."""
    return _glob_value(text, None, "--repeat takes GLOB=FACTOR with a factor >= 0 (e.g. 'nuscenes_*=4')")


def _mirror_pattern(text: str) -> Tuple[str, float]:
    """``[GLOB=]P`` of ``te-planner train --mirror`` -> (glob, probability), ``*`` without a glob."""
    return _glob_value(text, "*", "--mirror takes [GLOB=]P with P in [0, 1] (e.g. 'nuscenes_*=0.5' or 0.5)")


def _train(args: argparse.Namespace) -> int:
    import json
    import os
    from dataclasses import asdict, fields

    import torch

    from nuplan_te_planner.training import (
        SampleFiles,
        TrainConfig,
        missing_scenario_types,
        scenario_type_counts,
        train,
    )
    from nuplan_te_planner.training.trainer import RESUMABLE_CHANGES, STATE_FILE

    # settings a resumed run may change; elsewhere None means "the default"
    workflow = {name: getattr(args, name, None) for name in RESUMABLE_CHANGES}
    if args.resume:
        run_file = os.path.join(args.resume, "run.json")
        if not os.path.isfile(run_file):
            raise FileNotFoundError(f"{args.resume!r} is not a training run (no run.json)")
        with open(run_file) as f:
            run = json.load(f)
        if args.lr_milestones is not None:  # a new schedule for the epochs to come (the trainer checks the past)
            workflow["lr_milestones"] = tuple(args.lr_milestones)
        settings = run["config"]
        state_file = os.path.join(args.resume, STATE_FILE)
        if os.path.isfile(state_file):  # the settings the run last went on with (a resume may have changed some)
            settings = torch.load(state_file, map_location="cpu", weights_only=False)["config"]
        config = TrainConfig(**{**settings, **{k: v for k, v in workflow.items() if v is not None}})
        out, train_dir, valid_dir, init = args.resume, run["train"], run["valid"], run["init"]
        # runs written before mixes were possible name one directory
        train_dir = [train_dir] if isinstance(train_dir, str) else train_dir
        valid_dir = [valid_dir] if isinstance(valid_dir, str) else valid_dir
    else:
        if not args.train or not args.out:
            raise ValueError("te-planner train needs --train DIR and --out DIR (or --resume RUN_DIR)")
        defaults = {f.name: f.default for f in fields(TrainConfig)}
        config = TrainConfig(
            batch_size=args.batch_size,
            learning_rate=args.lr,
            lr_milestones=defaults["lr_milestones"] if args.lr_milestones is None else tuple(args.lr_milestones),
            warmup_steps=args.warmup_steps,
            head_lr_scale=args.head_lr_scale,
            score_lr_scale=args.score_lr_scale,
            plan_lr_scale=args.plan_lr_scale,
            bucket_batches=args.bucket_batches,
            seed=args.seed,
            device=args.device,
            encoder_layers=args.encoder_layers,
            decoder_levels=args.decoder_levels,
            max_steps_per_epoch=args.max_steps_per_epoch,
            control_bound_weight=args.control_bound_weight,
            score_temperature_m=args.score_temperature,
            level_loss_weights=_floats(args.level_weights) if args.level_weights else (),
            zero_init_plan_output=args.zero_init_plan_output,
            precision=args.precision,
            dropout=args.dropout,
            motion_prior=args.motion_prior,
            repeats=tuple(_repeat_pattern(text) for text in args.repeat),
            mirrors=tuple(_mirror_pattern(text) for text in args.mirror),
            **{k: defaults[k] if v is None else v for k, v in workflow.items()},
        )
        out, train_dir, valid_dir, init = args.out, args.train, args.valid, args.init
    train_set = SampleFiles.from_directories(train_dir, neighbors=config.neighbors)
    valid_set = SampleFiles.from_directories(valid_dir, neighbors=config.neighbors) if valid_dir else None
    types = {"train_types": scenario_type_counts(train_set.paths)}
    if valid_set is not None:
        types["valid_types"] = scenario_type_counts(valid_set.paths)
    unseen = missing_scenario_types(train_set.paths, valid_set.paths) if valid_set is not None else []
    lead = int(os.environ.get("RANK", "0")) == 0
    if unseen and lead:
        print(
            f"warning: the validation samples hold {len(unseen)} scenario types that no training sample has: "
            f"{', '.join(unseen)} (an export that stopped half-way? `te-planner dataset` resumes it); the run goes "
            "on, validated on situations it never trains on",
            file=sys.stderr,
        )
    if not args.resume and lead:
        os.makedirs(out, exist_ok=True)
        with open(os.path.join(out, "run.json"), "w") as f:
            dirs = (("train", train_dir), ("valid", valid_dir))
            paths = {k: [os.path.abspath(d) for d in v] if v else None for k, v in dirs}
            json.dump({**paths, "init": init, "config": asdict(config), **types}, f, indent=1)
    if not args.quiet and lead:
        print(f"{len(train_set)} training samples, {len(valid_set) if valid_set else 0} validation samples")
        print("training samples per scenario type: " + ", ".join(f"{k} {v}" for k, v in types["train_types"].items()))
    result = train(
        train_set,
        valid_set,
        out,
        config,
        init_checkpoint=init,
        progress=not args.quiet,
        resume=bool(args.resume),
        max_minutes=args.max_minutes,
    )
    if not result.finished:
        print(
            f"stopped at step {result.step} ({result.samples} samples); continue with: te-planner train --resume {out}"
        )
    elif result.logs:
        best = min(result.logs, key=lambda log: (log.valid or log.train)["planner_ade"])
        print(f"best epoch {best.epoch}: {best.row()}\nstate dicts and train_log.csv in {out}/ (best.pth)")
    return 0


def _calibrate(args: argparse.Namespace) -> int:
    from nuplan_te_planner.model import GameFormer, GateConfig, load_gameformer
    from nuplan_te_planner.model.checkpoint import resolve_checkpoint
    from nuplan_te_planner.training import SampleFiles, calibrate_thresholds, evaluate
    from nuplan_te_planner.training.calibration import per_level_statistics
    from nuplan_te_planner.training.trainer import constant_velocity_metrics

    gate = GateConfig(freeze_ego=args.freeze_ego, normalization=args.normalization)
    path = resolve_checkpoint(args.checkpoint)
    model = load_gameformer(path, gate=gate) if path else GameFormer(gate=gate).eval()
    samples = SampleFiles.from_directories(args.samples, neighbors=model.neighbors)
    result = calibrate_thresholds(model, samples, args.fractions)
    print(f"thresholds {list(round(t, 4) for t in result.thresholds)} over {len(samples)} samples")
    for k, (share, count) in enumerate(zip(result.frozen_share, result.candidates), start=1):
        print(f"  before level {k}: {100 * share:.1f}% of {count} active candidate agents frozen")
    rows = {"gate off": None, "calibrated": result.thresholds}
    if args.compare:
        rows[f"{args.compare}"] = _thresholds(args.compare)
    levels = per_level_statistics(model, samples)
    print(
        f"\nThe neighbours per game level, gate off ({levels[0]['count']} neighbours; best-of-6 ADE of the "
        f"{levels[0]['ade_count']} with a logged future; the cost of freezing an agent at a level: its best-of-6 ADE "
        "there minus the last level's):\n"
        "| level | TE median | TE mean | best-of-6 ADE m | rank correlation of TE and the cost of freezing |\n"
        "| ---: | ---: | ---: | ---: | ---: |"
    )
    for k, row in enumerate(levels):
        correlation = f"{row['te_cost_correlation']:.2f}" if "te_cost_correlation" in row else "(last level)"
        print(f"| {k} | {row['median']:.4g} | {row['mean']:.4g} | {row['min_ade_m']:.3f} | {correlation} |")
    print()
    columns = ("agent-decodes per scene", "planner ADE m", "planner FDE m", "predictor ADE m", "predictor FDE m")
    print("| gate | " + " | ".join(columns) + " | miss rate |")
    print("| --- | ---: | ---: | ---: | ---: | ---: | ---: |")

    def print_row(name: str, m: dict, decodes: str) -> None:
        print(
            f"| {name} | {decodes} | {m['planner_ade']:.3f} | {m['planner_fde']:.3f} "
            f"| {m['predictor_ade']:.3f} | {m['predictor_fde']:.3f} | {m['predictor_miss_rate']:.3f} |"
        )

    for name, thresholds in rows.items():
        model.set_thresholds(thresholds)
        m = evaluate(model, samples)
        print_row(name, m, f"{m['agent_decodes']:.2f}")
    print_row("constant velocity (one mode)", constant_velocity_metrics(samples), "")
    if args.by_type:
        model.set_thresholds(None)
        print("\n| scenario type | frames | planner ADE m (CV) | predictor ADE m (CV) | miss rate (CV) |")
        print("| --- | ---: | ---: | ---: | ---: |")
        for kind, group in samples.by_scenario_type().items():
            m, cv = evaluate(model, group), constant_velocity_metrics(group)
            print(
                f"| {kind} | {len(group)} | {m['planner_ade']:.3f} ({cv['planner_ade']:.3f}) "
                f"| {m['predictor_ade']:.3f} ({cv['predictor_ade']:.3f}) "
                f"| {m['predictor_miss_rate']:.3f} ({cv['predictor_miss_rate']:.3f}) |"
            )
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from nuplan_te_planner.model import load_gameformer
    from nuplan_te_planner.model.checkpoint import resolve_checkpoint
    from nuplan_te_planner.training import SampleFiles
    from nuplan_te_planner.training.evaluation import (
        evaluation_rows,
        format_behaviour_rows,
        format_rows,
        format_scenario_type_rows,
        format_type_rows,
        scenario_type_rows,
    )

    path = resolve_checkpoint(args.checkpoint)
    if path is None:
        raise ValueError("te-planner evaluate needs a checkpoint (the shipped one unless --checkpoint is given)")
    model = load_gameformer(path)
    samples = SampleFiles.from_directories(args.samples, neighbors=model.neighbors)
    thresholds = _thresholds(args.thresholds) if args.thresholds else None
    rows = evaluation_rows(model, samples, thresholds)
    gate = f"thresholds {list(thresholds)}" if thresholds else "gate off"
    print(f"{path}, {gate}, {len(samples)} frames; lengths in metres, 8 s horizon (or the logged part of it)")
    print(format_rows(rows))
    print("\nThe neighbours per agent type (gate as above):\n")
    print(format_type_rows(rows))
    print(
        "\nThe plan head per logged ego behaviour (its mean speed over the logged future against its current "
        "speed, +-1 m/s):\n"
    )
    print(format_behaviour_rows(rows))
    if args.by_scenario_type:
        print("\nThe plan head and the neighbours per Synth14 scenario type (gate as above):\n")
        print(format_scenario_type_rows(scenario_type_rows(model, samples, thresholds)))
    return 0


def _export_checkpoint(args: argparse.Namespace) -> int:
    from nuplan_te_planner.model.checkpoint import write_half_checkpoint

    digest = write_half_checkpoint(args.source, args.target)
    print(f"{args.target} (float16), sha256 {digest} in {args.target}.sha256")
    return 0


def _planner_option_names() -> Tuple[str, ...]:
    from nuplan_te_planner.runner.suite import PlannerSpec

    return tuple(f.name for f in dataclasses.fields(PlannerSpec) if f.name not in ("name", "checkpoint", "device"))


#: The TE planner's options of ``simulate`` and ``render``: the :class:`PlannerSpec` fields besides the planner's name,
#: checkpoint and device, each an option of :func:`_add_planner_options` that ``--preset`` may set.
PLANNER_OPTIONS = _planner_option_names()


def _add_planner_options(parser: argparse.ArgumentParser) -> None:
    """The TE planner's options; those of :data:`PLANNER_OPTIONS` are left unset unless given (``--preset``, then
    :class:`PlannerSpec`, fill the rest)."""
    unset = argparse.SUPPRESS
    parser.add_argument("--checkpoint", default=None, help=CHECKPOINT_HELP)
    parser.add_argument(
        "--preset",
        choices=["synth14", "reallogs"],
        default=None,
        help="synth14: the options the shipped checkpoint runs best with (its calibrated gate, hedged forecasts, "
        "the plan head and the centre lines as candidates, PDM-Hybrid's output at 2 s; make demo's); reallogs: the "
        "same with the gate calibrated on recorded-log frames (make reallogs'); options given beside it override it",
    )
    parser.add_argument("--thresholds", type=_thresholds, default=unset, help=THRESHOLDS_HELP + " (default: 30,28)")
    parser.add_argument(
        "--forecast-mode",
        default=unset,
        help="the agents' futures the scorer checks: most_likely (default) / weighted (the model's), "
        "constant_velocity, or hedged (the worst of most_likely and constant_velocity)",
    )
    parser.add_argument(
        "--hybrid-horizon",
        dest="hybrid_horizon_s",
        type=float,
        default=unset,
        metavar="S",
        help="PDM-Hybrid's output: the scored winner up to S seconds, the planner head's plan after (default: off)",
    )
    parser.add_argument(
        "--candidate-sources",
        nargs="+",
        default=unset,
        metavar="SOURCE",
        help="the TE planner's candidates: ego_modes planner_plan centerline (default: all three)",
    )
    parser.add_argument(
        "--progress-on-route-only",
        action="store_true",
        default=unset,
        help="score a candidate's progress only until its centre leaves the route's lanes (nuPlan's rule)",
    )
    parser.add_argument(
        "--lane-changes",
        action="store_true",
        default=unset,
        help="centre-line proposals that change into a route lane beside the ego's (default: off, as PDM-Closed)",
    )
    parser.add_argument(
        "--precision",
        choices=INFERENCE_PRECISIONS,
        default=unset,
        help="the model forward's arithmetic: 32 (float32, default), bf16 (bfloat16 autocast: about 0.6x the forward's "
        "time on CPUs with AVX512-BF16 or AMX, centimetres from float32's outputs), auto (bf16 where the device "
        "computes it natively)",
    )
    parser.add_argument("--device", default="cpu", help=DEVICE_HELP)


def build_parser() -> argparse.ArgumentParser:
    """The ``te-planner`` command line (every subcommand and option)."""
    parser = argparse.ArgumentParser(prog="te-planner", description=__doc__.splitlines()[0])
    parser.add_argument("-v", "--verbose", action="store_true", help="log warnings of every planner step")
    sub = parser.add_subparsers(dest="command", required=True)
    sim = sub.add_parser("simulate", help="run a planner on the suite and print nuPlan-style results")
    sim.add_argument("--suite", default="synth14", choices=["synth14", "reallogs"])
    sim.add_argument(
        "--data",
        nargs="+",
        default=None,
        metavar="PATH",
        help="--suite reallogs: ScenarioNet .pkl files / databases and CommonRoad .xml files, folders searched "
        "recursively",
    )
    sim.add_argument(
        "--egos-per-log",
        type=int,
        default=1,
        help="--suite reallogs: scenarios per log file (the logged ego first, then the longest-observed vehicles)",
    )
    sim.add_argument("--challenge", default="all", choices=["all", *CHALLENGES])
    sim.add_argument("--planner", default="te_planner", choices=PLANNERS)
    sim.add_argument("--scenarios-per-type", type=int, default=1)
    sim.add_argument("--seed", type=int, default=0)
    sim.add_argument(
        "--seeds",
        type=_seeds,
        default=None,
        help="Synth14: several seeds, one scenario per type each, e.g. 2-11 (the held-out evaluation seeds: never "
        "used to train, calibrate or tune); adds the per-seed table and the worst scenario per type",
    )
    sim.add_argument("--types", nargs="+", default=None, help="scenario types (default: all 14)")
    sim.add_argument("--workers", type=int, default=2)
    _add_planner_options(sim)
    sim.add_argument("--out", default="results/synth14")
    sim.add_argument("--quiet", action="store_true")
    sim.set_defaults(func=_simulate)
    ren = sub.add_parser("render", help="draw a TE-planner run: bird's-eye frames, TE per game level, optional GIF")
    ren.add_argument("--type", default=None, help="a Synth14 scenario type")
    ren.add_argument("--data", default=None, metavar="FILE", help="a recorded log file instead (.pkl / .xml)")
    ren.add_argument("--index", type=int, default=0, help="--data: which of the file's scenarios (egos) to draw")
    ren.add_argument("--seed", type=int, default=0)
    ren.add_argument("--challenge", default="closed_loop_nonreactive_agents", choices=list(CHALLENGES[1:]))
    _add_planner_options(ren)
    ren.add_argument("--every", type=float, default=3.0, help="seconds between frames")
    ren.add_argument("--gif", action="store_true")
    ren.add_argument("--out", default="results/render")
    ren.set_defaults(func=_render)
    nup = sub.add_parser("nuplan", help="nuPlan's run_simulation with planner=te_gameformer (needs nuplan-devkit)")
    nup.add_argument("--challenge", default="all", choices=["all", *CHALLENGES])
    nup.add_argument("--planner", default="te_gameformer", help="a config/planner preset, or [a,b] for several")
    nup.add_argument(
        "--scenario-builder",
        default="synth14",
        help="synth14, reallogs (recorded logs, with --data), or nuPlan's (e.g. nuplan) for nuPlan's own data",
    )
    nup.add_argument(
        "--scenario-filter", default=None, help="default: synth14, or reallogs for --scenario-builder reallogs"
    )
    nup.add_argument(
        "--data", nargs="+", default=None, metavar="PATH", help="--scenario-builder reallogs: folders of recorded logs"
    )
    nup.add_argument("--out", default="results/nuplan")
    nup.add_argument("--dry-run", action="store_true", help="print the command lines only")
    nup.add_argument("overrides", nargs="*", help="further Hydra overrides, e.g. worker=sequential")
    nup.set_defaults(func=_nuplan)
    chk = sub.add_parser("crosscheck", help="our metrics on a Synth14 run_simulation output, next to nuPlan's scores")
    chk.add_argument("run_dir", help="a run_simulation output_dir (one challenge)")
    chk.add_argument("--planner", default=None, help="only this planner's logs")
    chk.set_defaults(func=_crosscheck)
    sub_check = sub.add_parser(
        "submission-check",
        help="nuPlan's submission server and RemotePlanner over gRPC on Synth14, beside an in-process run (devkit)",
    )
    sub_check.add_argument("--challenge", default="all", choices=["all", *CHALLENGES])
    sub_check.add_argument("--planner", default="te_gameformer_synth14", help="the config/planner preset served")
    sub_check.add_argument("--seed", type=int, default=0, help="the Synth14 seed (one scenario per type)")
    sub_check.add_argument("--types", nargs="+", default=None, help="Synth14 scenario types (default: all 14)")
    sub_check.add_argument(
        "--step-timeout", type=float, default=None, help="RemotePlanner's compute_trajectory_timeout [s] (devkit: 1)"
    )
    sub_check.add_argument("--torch-threads", type=int, default=1, help="torch threads of the planner (both runs)")
    sub_check.add_argument("--out", default="results/submission_check")
    sub_check.set_defaults(func=_submission_check)
    data = sub.add_parser("dataset", help="write Synth14 training samples (GameFormer-Planner's processed-data layout)")
    data.add_argument("--out", required=True)
    data.add_argument(
        "--source",
        default="synth14",
        choices=["synth14", "reallogs"],
        help="synth14 (generated scenarios) or reallogs (the logs under --data, written to OUT/{train,valid,test})",
    )
    data.add_argument("--data", nargs="+", default=None, help="reallogs: log files or folders (searched recursively)")
    data.add_argument(
        "--test-groups",
        nargs="*",
        default=[],
        metavar="G",
        help="reallogs: groups held out for testing (fnmatch patterns on <source>/<file stem>, CommonRoad "
        "<source>/<location>, e.g. 'ngsim/USA_Lanker' 'nuscenes/*0757')",
    )
    data.add_argument("--valid-groups", nargs="*", default=[], metavar="G", help="reallogs: groups for validation")
    data.add_argument("--train-groups", nargs="*", default=[], metavar="G", help="reallogs: groups kept for training")
    data.add_argument("--valid-share", type=float, default=0.15, help="reallogs: other groups' share (by hash)")
    data.add_argument("--test-share", type=float, default=0.15, help="reallogs: other groups' share (by hash)")
    data.add_argument(
        "--min-future-steps", type=int, default=10, help="reallogs: logged ego future a sample needs (0.1 s steps)"
    )
    data.add_argument("--types", nargs="+", default=None, help="scenario types (default: all 14)")
    data.add_argument(
        "--seeds",
        type=int,
        nargs=2,
        default=(1000, 30),
        metavar=("FIRST", "COUNT"),
        help="seeds per type (default 1000 30; the evaluation suite uses seeds from 0, keep them apart)",
    )
    data.add_argument("--stride", type=int, default=5, help="log steps between samples")
    data.add_argument("--workers", type=int, default=1, help="processes (files already written are skipped)")
    data.add_argument("--quiet", action="store_true", help="no progress bar")
    data.set_defaults(func=_dataset)
    nds = sub.add_parser("nuplan-dataset", help="training samples from nuPlan scenarios (needs nuplan-devkit)")
    nds.add_argument("--scenario-builder", default="nuplan", help="nuPlan's (nuplan, nuplan_mini) or synth14")
    nds.add_argument("--scenario-filter", default="test14_random", help="a scenario_filter config name")
    nds.add_argument("--out", required=True, help="sample directory (also nuPlan's output_dir)")
    nds.add_argument("--stride", type=int, default=5, help="iterations between samples")
    nds.add_argument(
        "overrides",
        nargs="*",
        help="further Hydra overrides, e.g. scenario_builder.data_root=... worker=ray_distributed (default sequential)",
    )
    nds.set_defaults(func=_nuplan_dataset)
    cal = sub.add_parser("calibrate", help="TE thresholds that freeze a chosen share of agents, for a checkpoint")
    cal.add_argument("--checkpoint", default=None, help=CHECKPOINT_HELP)
    cal.add_argument(
        "--samples", nargs="+", required=True, metavar="DIR", help="sample directories (te-planner dataset)"
    )
    cal.add_argument("--fractions", type=float, nargs="+", required=True, help="share frozen before each level")
    cal.add_argument("--freeze-ego", action="store_true")
    cal.add_argument("--normalization", default="step", choices=["step", "displacement", "final"])
    cal.add_argument("--compare", default=None, help="thresholds to list too, e.g. 30,28")
    cal.add_argument(
        "--by-type", action="store_true", help="also a table per Synth14 scenario type: gate off vs constant velocity"
    )
    cal.set_defaults(func=_calibrate)
    ev = sub.add_parser(
        "evaluate", help="a checkpoint's forecasts and plan against constant velocity on samples, per source"
    )
    ev.add_argument("--checkpoint", default=None, help=CHECKPOINT_HELP)
    ev.add_argument("--samples", nargs="+", required=True, metavar="DIR", help="sample directories")
    ev.add_argument("--thresholds", default=None, help="the TE gate's thresholds, e.g. 30,28 (default: gate off)")
    ev.add_argument(
        "--by-scenario-type",
        action="store_true",
        help="one more table: the plan head and the neighbours per Synth14 scenario type (one more pass over those "
        "frames)",
    )
    ev.set_defaults(func=_evaluate)
    tr = sub.add_parser("train", help="train GameFormer by imitation (GameFormer-Planner's recipe by default)")
    tr.add_argument(
        "--train",
        nargs="+",
        default=None,
        metavar="DIR",
        help="directories of sample .npz files, read as needed (several: a mix, e.g. Synth14 and recorded logs)",
    )
    tr.add_argument("--valid", nargs="+", default=None, metavar="DIR", help="validation sample directories")
    tr.add_argument("--out", default=None, help="the run directory: state dicts, logs, training state")
    tr.add_argument(
        "--resume", default=None, metavar="RUN_DIR", help="continue a stopped run (its settings, data and state)"
    )
    tr.add_argument("--max-minutes", type=float, default=None, help="stop cleanly after M minutes (resumable)")
    tr.add_argument("--epochs", type=int, default=None, help="default 20; with --resume: extend the run")
    tr.add_argument("--batch-size", type=int, default=32)
    tr.add_argument("--lr", type=float, default=1e-4)
    tr.add_argument(
        "--lr-milestones",
        type=int,
        nargs="*",
        default=None,
        help="epochs after which the rate is halved (default 10 12 14 16 18); with --resume: a new schedule ahead",
    )
    tr.add_argument("--warmup-steps", type=int, default=0, help="linear learning-rate warm-up (default: none)")
    tr.add_argument(
        "--head-lr-scale",
        type=float,
        default=1.0,
        help="learning-rate factor of the Gaussian heads' output layers (default 1, as GameFormer-Planner)",
    )
    tr.add_argument(
        "--score-lr-scale",
        type=float,
        default=1.0,
        help="learning-rate factor of the mode-score heads (default 1; a checkpoint fine-tuned with another "
        "--motion-prior must learn anew which mode is likely)",
    )
    tr.add_argument(
        "--plan-lr-scale",
        type=float,
        default=1.0,
        help="learning-rate factor of the planner head (route encoder and fusion, plan decoder; default 1)",
    )
    tr.add_argument(
        "--repeat",
        action="append",
        default=[],
        metavar="GLOB=FACTOR",
        help="draw the training samples whose name matches GLOB FACTOR times per epoch (e.g. 'nuscenes_*=4'; 0.5: "
        "a random half of them each epoch); repeatable, the first matching pattern counts, the rest once",
    )
    tr.add_argument(
        "--mirror",
        action="append",
        default=[],
        metavar="[GLOB=]P",
        help="mirror each drawn sample whose name matches GLOB (default: every sample) about the ego's heading "
        "(y -> -y: left-hand traffic, a left turn a right one) with probability P, e.g. 'nuscenes_*=0.5'; "
        "repeatable, the first matching pattern counts, the rest are never mirrored (default: no augmentation)",
    )
    tr.add_argument("--max-steps-per-epoch", type=int, default=None)
    tr.add_argument(
        "--bucket-batches",
        type=int,
        default=0,
        metavar="B",
        help="batches of similar-size samples (sorted within windows of B batches), so the padding trim saves more",
    )
    tr.add_argument("--encoder-layers", type=int, default=3)
    tr.add_argument("--decoder-levels", type=int, default=2)
    tr.add_argument("--seed", type=int, default=3407)
    tr.add_argument("--device", default="cpu", help="cpu, cuda (with torchrun: one GPU per process)")
    tr.add_argument("--precision", default="32", choices=TRAINING_PRECISIONS, help="autocast precision")
    tr.add_argument("--dropout", type=float, default=None, help="every dropout of the model (default: its 0.1)")
    tr.add_argument("--workers", type=int, default=None, help="DataLoader worker processes (default 0)")
    tr.add_argument("--threads", type=int, default=None, help="torch threads per process (default: the cores)")
    tr.add_argument("--checkpoint-every-steps", type=int, default=None, metavar="K", help="save the training state")
    tr.add_argument("--validate-every-steps", type=int, default=None, metavar="N", help="a curve.csv row")
    tr.add_argument("--init", default=None, help="a state dict to start from")
    tr.add_argument(
        "--motion-prior",
        default=None,
        choices=list(MOTION_PRIORS),
        help="what the decoders' means are offsets from: the agent's current position (none, GameFormer-Planner), "
        "its constant-velocity path, or one path per mode of a kinematic fan (kinematic_fan_by_type: with mode "
        "scores from a prior per agent type; kinematic_fan_by_type_ego_cv: that for the neighbours, the ego on its "
        "constant-velocity path); default: none, or the --init checkpoint's own",
    )
    tr.add_argument(
        "--score-temperature",
        type=float,
        default=0.0,
        metavar="M",
        help="soft targets for the mode scores: softmax(-distance / M) over the modes' mean distances to the logged "
        "future, metres, so that the top score goes to a mode close in more futures (default 0: the best mode "
        "alone, GameFormer-Planner's)",
    )
    tr.add_argument(
        "--level-weights",
        default=None,
        metavar="W0,W1,...",
        help="a weight per game level (0 .. decoder levels) of its imitation loss, e.g. 3,1,1 to train level 0 "
        "harder, the level whose predictions the TE gate carries for the agents it freezes (default: 1 each, "
        "GameFormer-Planner's sum)",
    )
    tr.add_argument(
        "--control-bound-weight",
        type=float,
        default=0.0,
        help="weight of a penalty on plan controls beyond the dynamics layer's clamp (0: GameFormer-Planner's loss)",
    )
    tr.add_argument(
        "--zero-init-plan-output",
        action="store_true",
        help="start a fresh model's plan head at zero controls (a constant-velocity plan); ignored with --init",
    )
    tr.add_argument("--quiet", action="store_true")
    tr.set_defaults(func=_train)
    exp = sub.add_parser(
        "export-checkpoint", help="a state dict in float16 with its sha256 (how checkpoints/ ships one)"
    )
    exp.add_argument("source", help="a GameFormer state dict, e.g. <run>/best.pth")
    exp.add_argument("target", help="e.g. checkpoints/synth14_gameformer.pth")
    exp.set_defaults(func=_export_checkpoint)
    return parser


def main(argv: Optional[List[str]] = None) -> int:
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING if args.verbose else logging.ERROR, format="%(levelname)s %(message)s")
    try:
        return args.func(args)
    except (
        FileNotFoundError,
        ImportError,
        KeyError,
        ValueError,
    ) as error:  # a caller's mistake: say what, without a traceback
        message = error.args[0] if isinstance(error, KeyError) and error.args else error
        print(f"te-planner: error: {message}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
