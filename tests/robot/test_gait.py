"""The scripted gait: command shapes and ranges, and the robot walking with it."""

import dataclasses

import numpy as np
import pytest

from tripod.robot.gait import GaitParams, gait_commands, leg_sequence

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


@pytest.mark.slow
def test_tuned_gaits_walk_100_mm_in_four_directions():
    """Issue #3: the committed gait moves the robot ≥ 100 mm in 1,000 steps (10 s) toward each
    of 4 directions (heading within 45°), without falling (|roll|, |pitch| < 40°)."""
    import jax
    import jax.numpy as jnp

    from tripod import fem
    from tripod.robot.gait import tuned_gait
    from tripod.robot.scenes import tripod_scene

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


def test_gait_controller_picks_the_gait_toward_the_goal_and_holds_it_for_a_cycle():
    from tripod.robot.gait import GaitController, cycle_length

    ctl = GaitController(CABLES, directions=(0.0, 90.0, 180.0, 270.0), speed_weighted=False)
    assert ctl.table.shape == (4, max(ctl.lengths), 9)
    assert list(ctl.lengths) == [cycle_length(g) for g in ctl.gaits]
    # headings are the nominal directions turned by the measured drift (within 30°)
    np.testing.assert_allclose(np.cos(ctl.headings - np.deg2rad([0, 90, 180, 270])), 1.0,
                               atol=1 - np.cos(np.deg2rad(30)))

    def obs(goal, yaw=0.0, pos=(0.0, 0.0)):
        o = np.zeros((1, 8), np.float32)
        o[0, :2], o[0, 5], o[0, 6:8] = pos, yaw, goal
        return o

    assert int(ctl.choose(obs((80.0, 0.0)))[0]) == 0
    assert int(ctl.choose(obs((0.0, 80.0)))[0]) == 1
    assert int(ctl.choose(obs((-80.0, 5.0)))[0]) == 2
    assert int(ctl.choose(obs((0.0, -80.0)))[0]) == 3
    assert int(ctl.choose(obs((0.0, 80.0), yaw=np.pi / 2))[0]) == 0  # robot frame
    assert int(ctl.choose(obs((10.0, 10.0), pos=(10.0, 90.0)))[0]) == 3  # relative to robot
    # a cycle toward +y plays to its end even when the goal moves behind the robot
    s = ctl.init(1)
    a, s = ctl.apply(s, obs((0.0, 80.0)))
    assert a.shape == (1, 9) and float(a.min()) >= -1.0 and float(a.max()) <= 1.0
    n1 = int(ctl.lengths[1])
    for _ in range(n1 - 1):
        a, s = ctl.apply(s, obs((0.0, -80.0)))
        assert int(s["gait"][0]) == 1
    assert int(s["phase"][0]) == 0
    a, s = ctl.apply(s, obs((0.0, -80.0)))
    assert int(s["gait"][0]) == 3
    np.testing.assert_allclose((np.asarray(a[0]) + 1) * 12.5, ctl.table[3, 0], atol=1e-5)


def test_gaits_turned_by_120_degrees_are_the_same_gait_on_the_next_leg():
    """Three-fold symmetry: the gait for d + 120° is the gait for d with every cable's role
    handed to the cable 120° further round (leg i, angle a → leg i + 1, angle a + 120°)."""
    from tripod.robot.gait import DIRECTIONS_12, GaitController, tuned_gait

    turn = [CABLES.index(f"leg{(i + 1) % 3}_c{(a + 120) % 360:03d}")
            for i in range(3) for a in (90, 210, 330)]
    for d in (0.0, 90.0, 180.0, 270.0):
        base = tuned_gait(d)
        for k in (1, 2):
            gp = tuned_gait(d + 120.0 * k)
            assert dataclasses.replace(gp, direction_deg=d, leg_offset=0) == base
            u0 = gait_commands(CABLES, 200, base)
            uk = gait_commands(CABLES, 200, gp)
            for _ in range(k):
                u0 = u0[:, np.argsort(turn)]  # column j of u0 moves to column turn[j]
            np.testing.assert_allclose(uk, u0, atol=1e-9)
    ctl = GaitController(CABLES)
    assert ctl.directions == DIRECTIONS_12 and ctl.table.shape[0] == 12
    assert (ctl.speeds > 100.0).all()  # mm per 1,000 steps, from the committed check
    # every one of the 12 walks within 30° of its direction in the committed 1,000-step check
    # (the turned copies drift differently: the walk is chaotic and the mesh not exactly
    # symmetric, so their headings are measured, not assumed)
    h = np.asarray(ctl.headings)
    assert (np.cos(h - np.deg2rad(DIRECTIONS_12)) > np.cos(np.deg2rad(30.0))).all()


def test_each_friction_model_gets_the_gaits_searched_on_it(tmp_path):
    """The smooth contact's shipped gaits were searched on it (their files say so) and its
    controller covers the 12 directions: each walks > 100 mm per 1,000 steps within 30° of its
    direction in the committed check; the projected and lagged models share the projected ones."""
    import json

    from tripod.robot.gait import (
        DIRECTIONS_12,
        GAIT_DIR,
        GaitController,
        model_gait_dir,
        tuned_gait,
    )

    assert model_gait_dir("projected") == model_gait_dir("lagged") == GAIT_DIR
    smooth = model_gait_dir("smooth")
    assert smooth != GAIT_DIR
    files = sorted(smooth.glob("dir*.json"))
    assert len(files) >= 4
    for f in files:
        assert json.loads(f.read_text())["friction_model"] == "smooth", f
    check = json.loads((smooth / "check-robust.json").read_text())
    assert check["friction_model"] == "smooth"
    ctl = GaitController(CABLES, gait_dir=smooth)
    assert ctl.directions == DIRECTIONS_12
    assert (ctl.speeds > 100.0).all()
    h = np.asarray(ctl.headings)
    assert (np.cos(h - np.deg2rad(DIRECTIONS_12)) > np.cos(np.deg2rad(30.0))).all()
    # not the projected model's table
    assert not np.array_equal(ctl.table, GaitController(CABLES).table)
    # a folder without searched gaits (a moved folder, a typo) is an error, not the defaults
    (tmp_path / "chaos.json").write_text("{}")
    with pytest.raises(FileNotFoundError, match="no searched gaits"):
        tuned_gait(0.0, tmp_path)
