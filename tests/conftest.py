"""Test configuration: float64 by default (float32 paths are tested with explicit dtypes)."""

from pathlib import Path

import jax
import pytest

jax.config.update("jax_enable_x64", True)

REFERENCE = Path(__file__).resolve().parents[2] / "shared" / "reference" / "sofa_tripod"


@pytest.fixture(scope="session")
def reference_dir():
    """The study's SOFA assets; tests using them skip cleanly when ../shared is absent."""
    if not (REFERENCE / "robot_50mm.vtk").exists():
        pytest.skip(f"study reference assets not found at {REFERENCE}")
    return REFERENCE
