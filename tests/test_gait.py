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


def test_tuned_gaits_walk_100_mm_in_four_directions():
    """Issue #3: the committed gait moves the robot ≥ 100 mm in 1,000 steps (10 s) toward each
    of 4 directions (heading within 45°), without falling (|roll|, |pitch| < 40°)."""
    import jax
    import jax.numpy as jnp

    from tripod import fem
    from tripod.gait import tuned_gait
    from tripod.scenes import tripod_scene

    sc = tripod_scene("tripod_coarse", dtype=jnp.float32)
    dirs = (0.0, 90.0, 180.0, 270.0)
    u = np.stack([gait_commands(sc.body.cable_names, 1000, tuned_gait(d)) for d in dirs], 1)
    sb = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (4,) + a.shape), sc.settled)
    _, traj = jax.jit(lambda s, u: fem.rollout(sc.body, sc.params, s, u, batched=True,
                                               save_every=20))(sb, jnp.asarray(u, jnp.float32))
    pose = sc.pose(traj.x)
    pos = np.asarray(pose.position)[:, :, :2] - np.asarray(sc.pose(sc.settled.x).position)[:2]
    tilt = np.degrees(np.abs(np.asarray(pose.rpy)[:, :, :2])).max(axis=(0, 2))
    for j, d in enumerate(dirs):
        r = np.deg2rad(d)
        along = pos[-1, j] @ [np.cos(r), np.sin(r)]
        side = pos[-1, j] @ [-np.sin(r), np.cos(r)]
        assert along >= 100.0, (d, along, side)
        assert abs(side) < along, (d, along, side)
        assert tilt[j] < 40.0, (d, tilt[j])
