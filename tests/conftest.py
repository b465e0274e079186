"""Shared fixtures. Tests that need ``../shared`` (the reference vectors) skip with a reason when it is absent."""

from __future__ import annotations

import pathlib

import pytest
import torch
from hypothesis import HealthCheck, settings

from nuplan_te_planner.benchmarks.inputs import random_inputs
from nuplan_te_planner.model import GameFormer

# The fuzz suite's profiles (tests/test_fuzz.py): "fast" in make test (derandomised: the same cases every run),
# "fuzz" for make fuzz (thousands of fresh cases).
_FUZZ_SETTINGS = dict(deadline=None, suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large])
settings.register_profile("fast", max_examples=150, derandomize=True, print_blob=True, **_FUZZ_SETTINGS)
settings.register_profile("fuzz", max_examples=5000, print_blob=True, **_FUZZ_SETTINGS)
settings.load_profile("fast")

REPO = pathlib.Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared"
REFERENCE = SHARED / "reference"


@pytest.fixture(scope="session")
def reference_files() -> pathlib.Path:
    if not (REFERENCE / "gameformer_reference_state_dict.pth").is_file():
        pytest.skip(f"reference vectors not found at {REFERENCE} (../shared is not beside this checkout)")
    return REFERENCE


@pytest.fixture(scope="session")
def model() -> GameFormer:
    """A randomly initialised GameFormer in nuPlan's configuration (no dataset or checkpoint needed)."""
    torch.manual_seed(7)
    return GameFormer(encoder_layers=3, decoder_levels=2).eval()


@pytest.fixture(scope="session")
def inputs():
    """Two scenes: 12 and 5 real neighbours (the first 10 of them are decoded)."""
    return random_inputs(batch=2, neighbors=(12, 5), seed=3)


def pytest_terminal_summary(terminalreporter):
    """The fuzz suite's cases per mutation and step times, when it ran."""
    import sys

    fuzzing = sys.modules.get("fuzzing")
    for line in fuzzing.STATS.summary() if fuzzing is not None else []:
        terminalreporter.write_line(line)
