"""Test configuration shared by tests/ and the doctests in the package folders.

float64 everywhere: every comparison against an independent truth (closed forms, MuJoCo,
finite differences) is made in double precision with explicit tolerances.
"""

import os

# MJX on CPU is 10-100x slower on chains of 5+ bodies without this (MJX-NOTES.md).
os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")
os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)


@pytest.fixture(autouse=True)
def _seed():
    np.random.seed(0)
