"""Shared data of the system identification tests."""

import pytest

from tripod import sysid


@pytest.fixture(scope="session")
def static_exp():
    """A static leg experiment; truth unknown to the fit; 0.5 mm marker noise, 2 N tension
    noise."""
    return sysid.generate("leg", "static", dict(E=9000.0, nu=0.22), rows=24, seed=3)
