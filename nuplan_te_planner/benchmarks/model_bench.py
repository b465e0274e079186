"""Forward latency and FLOPs of GameFormer, gate off and on (``make bench``).

For each device (CPU, and CUDA when present) and batch size (1 and 16) it runs three settings on scenes with 20 real
neighbours (ego + 10 decoded), 40 lanes, 3 crosswalks and 5 route lanes:

* ``gate off``: GameFormer as published;
* ``gate [30, 28]``: the paper's Test14-random thresholds;
* ``half frozen``: T^0 = the median level-0 TE of the decoded neighbours, T^1 = -inf, so that half of them are frozen
  after level 0 (the figure the project's issue asks for).

The same three settings also run through :mod:`~nuplan_te_planner.benchmarks.per_agent_loop` (GameFormer-Planner's
order of work: one call per agent, each recomputing the level's shared work) at the batch sizes of
``--per-agent-loop-batches`` (default 1), so that the gate's savings can be read for both structures.

It prints the median forward time over ``--runs`` runs after warm-up (all cases timed round-robin, one call of each
per round, so that drift of the host's speed does not favour one of them), the 90th percentile, the median time of
the decoder alone on the same encoder outputs (the part of the forward the gate acts on), FLOPs per forward
(``torch.utils.flop_counter``, whole model and decoder only), the agent-decodes per scene, and ratios against gate
off.
Weights are random (``torch.manual_seed(0)``) unless ``--checkpoint`` is given: FLOPs and time do not depend on the
weights, only on who is frozen.
"""

from __future__ import annotations

import argparse
import statistics
import time
from dataclasses import dataclass
from functools import partial
from typing import Callable, Dict, Hashable, List, Optional, Tuple

import torch
from torch.utils.flop_counter import FlopCounterMode

from nuplan_te_planner.benchmarks.inputs import random_inputs
from nuplan_te_planner.benchmarks.per_agent_loop import decode_per_agent, forward_per_agent
from nuplan_te_planner.model import GameFormer, GateConfig, load_gameformer

BATCHED = "batched"
PER_AGENT_LOOP = "per-agent loop"
FORWARD = "forward"  # what a timing case runs: the whole model ...
DECODER = "decoder"  # ... or its decoder alone, on encoder outputs computed once


@dataclass
class Row:
    device: str
    batch: int
    decoder: str  # BATCHED (this package's GameFormer) or PER_AGENT_LOOP
    setting: str
    median_ms: float
    p90_ms: float
    decoder_median_ms: float  # the decoder alone, on the same encoder outputs (the part the gate acts on)
    gflops: float
    decoder_gflops: float
    decodes_per_scene: float


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def time_interleaved(
    cases: Dict[Hashable, Tuple[Callable[[], object], Callable[[], object]]],
    device: torch.device,
    warmup: int,
    runs: int,
) -> Dict[Hashable, List[float]]:
    """Wall times [ms] of several ``name -> (prepare, fn)`` cases, taken round-robin: each round runs every case once
    (``prepare`` untimed, then ``fn`` timed), so that a host getting slower or faster during the benchmark shifts
    every case alike and the ratios between them stay fair. ``warmup`` untimed rounds, then ``runs`` timed ones."""
    samples: Dict[Hashable, List[float]] = {name: [] for name in cases}
    for round_index in range(warmup + runs):
        for name, (prepare, fn) in cases.items():
            prepare()
            _sync(device)
            start = time.perf_counter()
            fn()
            _sync(device)
            if round_index >= warmup:
                samples[name].append((time.perf_counter() - start) * 1000.0)
    return samples


def flops(fn: Callable[[], object]) -> int:
    counter = FlopCounterMode(display=False)
    with counter:
        fn()
    return counter.get_total_flops()


def half_frozen_threshold(model: GameFormer, inputs: Dict[str, torch.Tensor]) -> float:
    model.set_gate(None)
    with torch.inference_mode():
        out, _ = model(inputs)
    neighbours = out["agent_valid"].clone()
    neighbours[:, 0] = False
    # quantile averages the two middle values (torch's median takes the lower one), so that with an even number of
    # neighbours exactly half lie below the threshold
    return float(torch.quantile(out["level_0_entropy"][neighbours].double(), 0.5).item())


def bench_device(
    model: GameFormer, device: torch.device, batches: List[int], loop_batches: List[int], warmup: int, runs: int
) -> List[Row]:
    model = model.to(device)
    rows: List[Row] = []
    for batch in batches:
        inputs = {k: v.to(device) for k, v in random_inputs(batch=batch, neighbors=(20,), seed=batch).items()}
        settings: Dict[str, Optional[GateConfig]] = {
            "gate off": None,
            "gate [30, 28]": GateConfig(thresholds=(30.0, 28.0)),
            "half frozen": GateConfig(thresholds=(half_frozen_threshold(model, inputs), -float("inf"))),
        }
        decoders: Dict[str, Tuple[Callable[[], object], Callable[[Dict[str, torch.Tensor]], object]]] = {
            BATCHED: (partial(model, inputs), model.decoder)
        }
        if batch in loop_batches:
            decoders[PER_AGENT_LOOP] = (
                partial(forward_per_agent, model, inputs),
                partial(decode_per_agent, model.decoder),
            )
        with torch.inference_mode():
            encoded = model.encoder(inputs)  # the gate does not act on the encoder: one encoding for every setting
        measured = {}
        cases = {}
        for implementation, (forward, decode) in decoders.items():
            for name, gate in settings.items():
                model.set_gate(gate)
                with torch.inference_mode():
                    out, _ = forward()
                    measured[implementation, name] = (
                        flops(forward),
                        flops(partial(decode, encoded)),
                        float(out["agent_decodes"].float().mean().item()),
                    )
                cases[implementation, name, FORWARD] = (partial(model.set_gate, gate), forward)
                cases[implementation, name, DECODER] = (partial(model.set_gate, gate), partial(decode, encoded))
        with torch.inference_mode():
            times = time_interleaved(cases, device, warmup, runs)
        for (implementation, name), (total_flops, decoder_flops, decodes) in measured.items():
            samples = times[implementation, name, FORWARD]
            rows.append(
                Row(
                    device=device.type,
                    batch=batch,
                    decoder=implementation,
                    setting=name,
                    median_ms=statistics.median(samples),
                    p90_ms=sorted(samples)[max(0, int(0.9 * len(samples)) - 1)],
                    decoder_median_ms=statistics.median(times[implementation, name, DECODER]),
                    gflops=total_flops / 1e9 / batch,
                    decoder_gflops=decoder_flops / 1e9 / batch,
                    decodes_per_scene=decodes,
                )
            )
    model.set_gate(None)
    return rows


def print_table(rows: List[Row]) -> None:
    header = (
        f"{'device':6} {'batch':>5} {'decoder':14} {'setting':14} {'median ms':>10} {'p90 ms':>8} {'dec ms':>8} "
        f"{'GFLOPs/scene':>12} {'dec GFLOPs':>10} {'decodes':>7} {'time x':>7} {'dec time x':>10} {'dec FLOPs x':>11}"
    )
    print(header)
    print("-" * len(header))
    base = {(r.device, r.batch, r.decoder): r for r in rows if r.setting == "gate off"}
    for r in rows:
        b = base[(r.device, r.batch, r.decoder)]
        print(
            f"{r.device:6} {r.batch:5d} {r.decoder:14} {r.setting:14} {r.median_ms:10.2f} {r.p90_ms:8.2f} "
            f"{r.decoder_median_ms:8.2f} {r.gflops:12.3f} {r.decoder_gflops:10.3f} {r.decodes_per_scene:7.1f} "
            f"{r.median_ms / b.median_ms:7.2f} {r.decoder_median_ms / b.decoder_median_ms:10.2f} "
            f"{r.decoder_gflops / b.decoder_gflops:11.2f}"
        )
    print("\nratios are against 'gate off' with the same device, batch and decoder (x < 1: cheaper)")
    for (device, batch, decoder), b in base.items():
        half = next(
            r for r in rows if (r.device, r.batch, r.decoder) == (device, batch, decoder) and r.setting == "half frozen"
        )
        print(
            f"{device} batch {batch} {decoder}: half frozen saves "
            f"{100 * (1 - half.decoder_gflops / b.decoder_gflops):.1f}% of the decoder FLOPs, "
            f"{100 * (1 - half.decoder_median_ms / b.decoder_median_ms):.1f}% of the decoder time and "
            f"{100 * (1 - half.median_ms / b.median_ms):.1f}% of the forward time"
        )
    for (device, batch, decoder), b in base.items():
        if decoder == PER_AGENT_LOOP:
            batched = base[(device, batch, BATCHED)]
            print(
                f"{device} batch {batch}: the batched ungated forward takes {batched.median_ms / b.median_ms:.2f}x "
                f"the per-agent loop's time and {batched.decoder_gflops / b.decoder_gflops:.2f}x its decoder FLOPs"
            )


def main(argv: Optional[List[str]] = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--runs", type=int, default=50)
    parser.add_argument("--warmup", type=int, default=10)
    parser.add_argument("--batches", type=int, nargs="+", default=[1, 16])
    parser.add_argument(
        "--per-agent-loop-batches",
        type=int,
        nargs="*",
        default=[1],
        help="batch sizes that also run the per-agent-loop decoder (none: skip it)",
    )
    parser.add_argument("--checkpoint", default=None, help="a GameFormer-Planner state dict (default: random weights)")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads (default: torch's choice)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    torch.manual_seed(0)
    model = load_gameformer(args.checkpoint) if args.checkpoint else GameFormer().eval()
    devices = [torch.device("cpu")] + ([torch.device("cuda")] if torch.cuda.is_available() else [])
    print(
        f"torch {torch.__version__}, CPU threads {torch.get_num_threads()}, devices: "
        + ", ".join(torch.cuda.get_device_name(0) if d.type == "cuda" else "cpu" for d in devices)
    )
    rows: List[Row] = []
    for device in devices:
        rows += bench_device(model, device, args.batches, args.per_agent_loop_batches, args.warmup, args.runs)
    print_table(rows)


if __name__ == "__main__":
    main()
