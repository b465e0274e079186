"""A git revision's step functions against the working tree's, timed in one process (run by hand).

On a shared host the speed drifts by 20% between runs a minute apart, so a change to the step is timed against its
baseline in the same process, interleaved: this script loads ``--rev``'s source of the functions (``git show``;
the rest of the package is the working tree's), captures the inputs the working tree's planner passes to them on
Synth14 steps (the shipped checkpoint, ``--preset synth14``), and times both versions on those inputs, round by
round:

* ``proposals``: :func:`~nuplan_te_planner.scoring.proposals.centerline_proposals` (the IDM loop);
* ``rollouts``: :func:`~nuplan_te_planner.control.tracker.simulate_tracking` (LQR tracker + bicycle);
* ``reversing``: :func:`~nuplan_te_planner.scoring.forecasts.without_reversing` (the forecasts' loop);
* ``model``: the forward of ``--rev``'s :class:`~nuplan_te_planner.model.gameformer.GameFormer` with the working
  tree's weights and gate against the working tree's.

It also checks that both versions give the same outputs (largest absolute difference printed). Needs a git checkout
of the project. ``--data`` takes the steps from recorded logs instead (the first scenario of each file,
``--steps`` counted from its start, ``--preset reallogs``'s options); ``--functions`` picks what is compared (the
model's forward needs ``--rev``'s ``gameformer.py`` to work with the working tree's other modules). Examples, on
numpy 1.23 (nuPlan's) and one torch thread (nuPlan's workers)::

    python -m nuplan_te_planner.benchmarks.revision_ab --rev HEAD~1 --threads 1
    python -m nuplan_te_planner.benchmarks.revision_ab --rev 1ff3dad --functions proposals --data ../shared/reallogs
"""

from __future__ import annotations

import argparse
import importlib
import logging
import statistics
import subprocess
import sys
import time
import types
from pathlib import Path
from typing import Callable, Dict, List, Optional, Sequence, Tuple

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[2]
#: What is compared: name -> (the module's path in the repository, the function's name).
FUNCTIONS: Dict[str, Tuple[str, str]] = {
    "proposals": ("nuplan_te_planner/scoring/proposals.py", "centerline_proposals"),
    "rollouts": ("nuplan_te_planner/control/tracker.py", "simulate_tracking"),
    "reversing": ("nuplan_te_planner/scoring/forecasts.py", "without_reversing"),
}
MODEL_PATH = "nuplan_te_planner/model/gameformer.py"


def load_revision_module(rev: str, path: str) -> types.ModuleType:
    """The module at ``path`` as of git revision ``rev``; its imports resolve to the working tree's package (a
    revision whose module imports a name the working tree no longer has cannot be loaded)."""
    source = subprocess.run(
        ["git", "show", f"{rev}:{path}"], capture_output=True, text=True, check=True, cwd=REPO
    ).stdout
    name = f"_revision_{rev.replace('~', '_').replace('^', '_')}_{Path(path).stem}"
    module = types.ModuleType(name)
    module.__file__ = path
    sys.modules[name] = module  # dataclasses look their module up
    exec(compile(source, f"{rev}:{path}", "exec"), module.__dict__)
    return module


def bench_scenes(types_: Sequence[str], log_steps: Sequence[int], data: Optional[Sequence[str]]) -> List[object]:
    """The scenes the planner is run on: Synth14 seed 0 of each type at ``log_steps``, or with ``data`` the first
    scenario of each recorded-log file under those paths at ``log_steps`` after its start (within its duration)."""
    if not data:
        from nuplan_te_planner.scenarios.families import generate

        return [generate(t, 0).scene(step) for t in types_ for step in log_steps]
    from nuplan_te_planner.reallogs import find_log_files, log_scenarios

    scenes = []
    for path in find_log_files(list(data)):
        scenarios, _ = log_scenarios(path)
        if scenarios:
            first = scenarios[0]
            steps = {min(first.start_step + k, first.end_step) for k in log_steps}
            scenes.extend(first.scene(step) for step in sorted(steps))
    return scenes


def capture_calls(scenes: Sequence[object], options: Dict[str, object]) -> Tuple[object, Dict[str, List[tuple]]]:
    """Run the working tree's planner with ``options`` on ``scenes`` and record the arguments of each compared
    function."""
    import nuplan_te_planner.planner as planner_module
    import nuplan_te_planner.scoring.forecasts as forecasts_module
    from nuplan_te_planner.planner import PlannerConfig, TEPlanner

    calls: Dict[str, List[tuple]] = {name: [] for name in FUNCTIONS}
    patched = [
        (planner_module, "centerline_proposal_rows", "proposals"),  # the same arguments as centerline_proposals
        (planner_module, "simulate_tracking", "rollouts"),
        (forecasts_module, "without_reversing", "reversing"),
    ]
    originals = {}

    def recorder(function: Callable, name: str) -> Callable:
        def record(*args, **kwargs):
            # centerline_proposals (what is compared) takes no lane of a lane change under way; these single steps
            # have none (None), and revisions before it have no such argument
            recorded = {k: v for k, v in kwargs.items() if not (k == "committed_lane_id" and v is None)}
            calls[name].append((args, recorded))
            return function(*args, **kwargs)

        return record

    for module, attribute, name in patched:
        originals[(module, attribute)] = getattr(module, attribute)
        setattr(module, attribute, recorder(originals[(module, attribute)], name))
    try:
        planner = TEPlanner(config=PlannerConfig(**options))
        for scene in scenes:
            planner.plan(scene)
    finally:
        for (module, attribute), function in originals.items():
            setattr(module, attribute, function)
    return planner, calls


def _largest_difference(a: object, b: object) -> float:
    if a is None or b is None:
        return 0.0 if a is b else float("inf")
    if isinstance(a, torch.Tensor):
        return float((a.double() - b.double()).abs().max()) if a.numel() else 0.0
    if isinstance(a, np.ndarray):
        return float(np.nanmax(np.abs(a - b))) if a.size else 0.0
    if isinstance(a, dict):
        return max((_largest_difference(a[k], b[k]) for k in a), default=0.0)
    if isinstance(a, (tuple, list)):
        return max((_largest_difference(x, y) for x, y in zip(a, b)), default=0.0)
    if hasattr(a, "__dataclass_fields__"):
        return max(_largest_difference(getattr(a, f), getattr(b, f)) for f in a.__dataclass_fields__)
    return 0.0


def time_pair(old: Callable, new: Callable, inputs: List[tuple], rounds: int) -> Tuple[float, float]:
    """Median ms per call of ``old`` and ``new`` over ``rounds`` rounds, one pass over ``inputs`` each per round."""
    samples: Dict[str, List[float]] = {"old": [], "new": []}
    for _ in range(rounds):
        for label, function in (("old", old), ("new", new)):
            start = time.perf_counter()
            for args, kwargs in inputs:
                function(*args, **kwargs)
            samples[label].append((time.perf_counter() - start) * 1000.0 / len(inputs))
    return statistics.median(samples["old"]), statistics.median(samples["new"])


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--rev", default="HEAD", help="the git revision to compare the working tree with")
    parser.add_argument("--threads", type=int, default=1, help="torch threads (nuPlan's workers run one)")
    parser.add_argument("--rounds", type=int, default=21)
    parser.add_argument("--types", nargs="+", default=None, help="Synth14 types (default: all 14)")
    parser.add_argument(
        "--steps",
        nargs="+",
        type=int,
        default=None,
        help="log steps of each type (default 40 90), or with --data "
        "steps after each scenario's start (default 10 40 70)",
    )
    parser.add_argument(
        "--data", nargs="+", default=None, metavar="PATH", help="recorded logs (files or folders) instead of Synth14"
    )
    parser.add_argument(
        "--functions", nargs="+", choices=[*FUNCTIONS, "model"], default=None, help="what to compare (default: all)"
    )
    args = parser.parse_args(argv)
    logging.getLogger("nuplan_te_planner").setLevel(logging.ERROR)
    torch.set_num_threads(args.threads)
    from nuplan_te_planner.planner import SHIPPED_CHECKPOINT_OPTIONS, SHIPPED_CHECKPOINT_REALLOG_OPTIONS
    from nuplan_te_planner.scenarios.families import FAMILIES

    types_ = args.types or sorted(FAMILIES)
    steps = args.steps or ([10, 40, 70] if args.data else [40, 90])
    chosen = set(args.functions or [*FUNCTIONS, "model"])
    scenes = bench_scenes(types_, steps, args.data)
    options = SHIPPED_CHECKPOINT_REALLOG_OPTIONS if args.data else SHIPPED_CHECKPOINT_OPTIONS
    planner, calls = capture_calls(scenes, options)
    where = f"{len(scenes)} recorded-log scenes" if args.data else f"{len(types_)} Synth14 types x steps {steps}"
    print(
        f"{args.rev} against the working tree: {where}, numpy "
        f"{np.__version__}, torch {torch.__version__} with {args.threads} thread(s), {args.rounds} rounds\n"
    )
    print("| function | calls | largest difference | ms per call, " + args.rev + " | working tree | ratio |")
    print("| --- | ---: | ---: | ---: | ---: | ---: |")
    for name, (path, attribute) in FUNCTIONS.items():
        if name not in chosen:
            continue
        inputs = calls[name]
        if not inputs:
            print(f"| {name} | 0 | | | | |")
            continue
        old = getattr(load_revision_module(args.rev, path), attribute)
        new = getattr(importlib.import_module(path[:-3].replace("/", ".")), attribute)
        difference = max(_largest_difference(old(*a, **k), new(*a, **k)) for a, k in inputs)
        old_ms, new_ms = time_pair(old, new, inputs, args.rounds)
        print(f"| {name} | {len(inputs)} | {difference:.1e} | {old_ms:.3f} | {new_ms:.3f} | {new_ms / old_ms:.2f} |")

    if "model" not in chosen:
        return
    model = planner.model
    old_model = load_revision_module(args.rev, MODEL_PATH).GameFormer(
        gate=model.gate.config, motion_prior=model.motion_prior
    )
    old_model.load_state_dict(model.state_dict())
    old_model.eval()
    features = [planner.features.build(scene).tensors("cpu") for scene in scenes]
    inputs = [((f,), {}) for f in features]
    with torch.inference_mode():
        difference = max(_largest_difference(old_model(*a), model(*a)) for a, _ in inputs)
        old_ms, new_ms = time_pair(old_model, model, inputs, args.rounds)
    print(f"| model forward | {len(inputs)} | {difference:.1e} | {old_ms:.2f} | {new_ms:.2f} | {new_ms / old_ms:.2f} |")


if __name__ == "__main__":
    main()
