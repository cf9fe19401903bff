"""Test configuration shared by tests/ and the doctests in the package folders.

float64 everywhere: every comparison against an independent truth (closed forms, MuJoCo,
finite differences) is made in double precision with explicit tolerances.
"""

import os

os.environ.setdefault("XLA_FLAGS", "--xla_cpu_use_fusion_emitters=false")  # MJX on CPU, see MJX-NOTES
os.environ.setdefault("MPLBACKEND", "Agg")

import jax  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

jax.config.update("jax_enable_x64", True)


@pytest.fixture(autouse=True)
def _seed():
    np.random.seed(0)
