"""Shared fixtures: small synthetic drives with ground truth, the real data when it is present, and
an independent matrix exponential."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from vislam.core.datasets import synthetic

SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"


def expm(A, terms=40):
    """Matrix exponential by scaling and squaring of the Taylor series (independent of the closed forms)."""
    s = max(0, int(np.ceil(np.log2(max(np.linalg.norm(A), 1e-12)))) + 4)
    A = A / 2**s
    out, term = np.eye(len(A)), np.eye(len(A))
    for k in range(1, terms):
        term = term @ A / k
        out = out + term
    for _ in range(s):
        out = out @ out
    return out


def real_file(name: str) -> Path:
    """A file of ../shared/data, or a clean skip when the folder (or file) is absent."""
    path = SHARED_DATA / name
    if not path.is_file():
        pytest.skip(f"real dataset {name} not available (expected in {SHARED_DATA})")
    return path


@pytest.fixture(scope="session")
def small_drive():
    """120 frames, ~50 observations per frame, 1 px noise, biased noisy velocities, ground truth."""
    return synthetic.generate(synthetic.preset("small"), name="small")


@pytest.fixture(scope="session")
def noise_free_drive():
    """The small drive without pixel noise, velocity noise or bias: the truth is a fixed point."""
    cfg = synthetic.preset("small", pixel_sigma=0.0, velocity_noise_density=(0.0,) * 6, velocity_bias=(0.0,) * 6)
    return synthetic.generate(cfg, name="noise-free")
