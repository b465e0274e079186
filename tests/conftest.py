"""Shared fixtures. Tests that need ``../shared`` (the reference vectors) skip with a reason when it is absent."""

from __future__ import annotations

import pathlib

import pytest
import torch

from nuplan_te_planner.benchmarks.inputs import random_inputs
from nuplan_te_planner.model import GameFormer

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
