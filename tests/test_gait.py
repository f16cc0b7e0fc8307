"""The scripted gait: command shapes and ranges, and the robot walking with it."""

import numpy as np
import pytest

from tripod.gait import GaitParams, gait_commands, leg_sequence

CABLES = tuple(f"leg{i}_c{a:03d}" for i in range(3) for a in (90, 210, 330))


def test_gait_commands_are_in_range_and_periodic():
    gp = GaitParams(direction_deg=90.0)
    u = gait_commands(CABLES, 1000, gp)
    assert u.shape == (1000, 9)
    assert u.min() >= 0.0 and u.max() <= 25.0
    period = 3 * (gp.lift_steps + gp.place_steps) + gp.push_steps
    np.testing.assert_allclose(u[:period], u[period:2 * period])
    assert leg_sequence(0.0, "lead")[0] == 0 and leg_sequence(120.0, "lead")[0] == 1
    with pytest.raises(ValueError, match="amplitude"):
        GaitParams(amplitude=30.0)
    with pytest.raises(ValueError, match="leg<i>"):
        gait_commands(("bad",), 10)
