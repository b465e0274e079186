"""Training throughput (forward + backward + optimizer step), ``make bench``: the padded in-memory loop against the
streaming trainer, timed in one run.

Samples: Synth14, every type, seeds 1000.. (``--seeds``), every 20th log step, written to a temporary directory.
Settings, each :func:`~nuplan_te_planner.training.train` for ``--steps`` steps of batch ``--batch-size`` from fresh
weights, timed round-robin over ``--rounds`` rounds (so that the host's drift shifts them alike):

* ``padded, in memory``: a :class:`SampleSet` and the model without its padding trim, the plain sample order (what
  ``te-planner train`` did before the trim and the streaming);
* ``trimmed, streamed``: :class:`SampleFiles` through the ``DataLoader``, the model's padding trim (the default);
* ``trimmed, streamed, bucketed``: the same with ``bucket_batches`` 32 (batches of similar-size samples).

Prints samples per second (median over rounds) and the ratio to the first setting; with a GPU present, CUDA rows
(``precision auto``) follow. Throughput does not depend on the weights.
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from dataclasses import replace
from typing import Dict, List

import torch

from nuplan_te_planner.scenarios.families import FAMILIES
from nuplan_te_planner.training import SampleFiles, SampleSet, TrainConfig, train
from nuplan_te_planner.training.samples import export_synth14


def _rate(dataset, config: TrainConfig, steps: int) -> float:
    with tempfile.TemporaryDirectory() as run:
        start = time.perf_counter()
        train(dataset, None, run, replace(config, max_steps_per_epoch=steps), progress=False)
        return steps * config.batch_size / (time.perf_counter() - start)


def main(argv=None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=2, help="Synth14 seeds per type (from 1000)")
    parser.add_argument("--steps", type=int, default=6)
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--rounds", type=int, default=2)
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args(argv)
    torch.set_num_threads(args.threads)
    with tempfile.TemporaryDirectory() as data:
        export_synth14(sorted(FAMILIES), range(1000, 1000 + args.seeds), data, stride=20, workers=1)
        files = SampleFiles.from_directory(data, neighbors=10)
        memory = SampleSet.from_directory(data, neighbors=10)
        base = TrainConfig(epochs=1, batch_size=args.batch_size, seed=0, threads=args.threads)
        settings = {
            "padded, in memory": (memory, replace(base, trim_padding=False)),
            "trimmed, streamed": (files, base),
            "trimmed, streamed, bucketed": (files, replace(base, bucket_batches=32)),
        }
        devices = ["cpu"] + (["cuda"] if torch.cuda.is_available() else [])
        print(
            f"training throughput: {len(files)} Synth14 samples, batch {args.batch_size}, {args.steps} steps per "
            f"timing, {args.rounds} rounds round-robin, torch threads {args.threads}"
        )
        print("| device | setting | samples/s | vs padded |")
        print("| --- | --- | ---: | ---: |")
        for device in devices:
            rates: Dict[str, List[float]] = {name: [] for name in settings}
            for _ in range(args.rounds):
                for name, (dataset, config) in settings.items():
                    if device == "cuda":
                        config = replace(config, device="cuda", precision="auto", threads=None)
                    rates[name].append(_rate(dataset, config, args.steps))
            reference = statistics.median(rates["padded, in memory"])
            for name, values in rates.items():
                rate = statistics.median(values)
                print(f"| {device} | {name} | {rate:.1f} | {rate / reference:.2f} |")


if __name__ == "__main__":
    main()
