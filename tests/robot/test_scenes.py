"""Scenes: the leg and the robot assembled as the study's scene says, their read-outs."""

import dataclasses

import numpy as np
import pytest

from tripod.fem.contact import FRICTION_MODELS
from tripod.fem.mesh import load_mesh
from tripod.robot import scenes
from tripod.robot.pose import rotation_zyx


def test_study_floor_variants():
    f = scenes.study_floor()
    assert (f.friction_model, f.passes, f.height, f.distance) == ("projected", 2, -200.0, 5.0)
    assert scenes.study_floor(1).friction_model == "lagged"
    s = scenes.study_floor(2, "smooth")
    assert s.smooth and s.passes == 1
    with pytest.raises(ValueError):
        dataclasses.replace(scenes.STUDY_FLOOR, friction_model="sticky")


def test_cable_force_limit_follows_the_friction_model(smooth_robot):
    assert set(scenes.CABLE_TENSION_LIMIT) == set(FRICTION_MODELS)
    assert scenes.robot_config().max_cable_tension == 1.0e5  # the study floor's (projected)
    assert scenes.robot_config("smooth").max_cable_tension == 2.0e5
    assert scenes.robot_config("smooth").max_cable_speed == scenes.ROBOT_CONFIG.max_cable_speed
    # a scene built without a config takes its floor's limit
    assert smooth_robot.body.config.max_cable_tension == 2.0e5
    with pytest.raises(ValueError, match="sticky"):
        scenes.robot_config("sticky")


def test_feet_are_the_lowest_surface_nodes():
    m = load_mesh("tripod_coarse")
    feet = scenes.feet_nodes(m)
    z = m.nodes[:, 2]
    assert len(feet) == 24  # the standing coarse robot touches with these (see the scene)
    assert np.all(z[feet] < z.min() + scenes.FEET_HEIGHT)
    assert len(scenes.feet_nodes(m, 1e-9)) >= 3


def test_tip_rotation_angle_is_the_rigid_rotation():
    rest = np.random.default_rng(1).normal(0.0, 10.0, (12, 3))
    cur = rest @ rotation_zyx(0.0, 0.25, 0.0).T + 4.0
    assert scenes.tip_rotation_angle(rest, cur) == pytest.approx(0.25, abs=1e-9)


def test_leg_scene_reads_its_tip_and_robot_scene_its_platform():
    leg = scenes.leg_scene()
    assert leg.body.cable_names == ("c090", "c210", "c330") and leg.body.has_fixed
    tip = np.asarray(leg.tip(leg.body.rest_x))
    np.testing.assert_allclose(tip[2], leg.mesh.nodes[leg.mesh.node_set("leg_tip"), 2].mean())
    robot = scenes.tripod_scene(floor=None)
    assert robot.body.n_cables == 9 and not robot.body.has_fixed and robot.settle_steps == 0
    pose = robot.pose(robot.body.rest_x)
    np.testing.assert_allclose(np.asarray(pose.rpy), 0.0, atol=1e-6)
    # the trefoil's centre (the generated mesh is not exactly symmetric: 3.5 mm off here)
    np.testing.assert_allclose(np.asarray(pose.position)[:2], 0.0, atol=5.0)


def test_robot_scene_rejects_meshes_without_its_sets():
    leg = load_mesh("leg_coarse")
    with pytest.raises(ValueError, match="platform"):
        scenes.tripod_scene(leg)


def test_contact_slots_follow_the_foot_mesh():
    """The constraint contacts' preconditioner slots are a share of the foot nodes, so a finer
    foot gets more (the coarse robot's 32 stand); node blocks alone take none."""
    coarse = scenes.tripod_scene("tripod_coarse")
    assert coarse.body.contact_slots == 32 and len(coarse.body.slot_nodes) == 48
    fine = scenes.tripod_scene("tripod_fine")
    n_cand = len(fine.body.slot_nodes)
    assert fine.body.contact_slots == int(np.ceil(scenes.CONTACT_SLOT_SHARE * n_cand)) == 95
    assert scenes.tripod_scene("tripod_coarse", contact_slots=40).body.contact_slots == 40
    # above the dense limit the two-level preconditioner takes the same slots (its own
    # columns), but no roaming ones (gathered per copy from a dense inverse); node blocks none
    big = scenes.tripod_scene("tripod_coarse",
                              config=scenes.robot_config().replace(dense_max_dofs=1000))
    assert not big.body.dense_precond and big.body.contact_slots == 32
    assert big.body.precond_slot_cols.shape == (3 * big.body.n_nodes, 3 * 48)
    smooth_big = scenes.tripod_scene(
        "tripod_coarse", floor=scenes.study_floor(model="smooth"),
        config=scenes.robot_config("smooth").replace(dense_max_dofs=1000))
    assert smooth_big.body.contact_slots == 24 and smooth_big.body.contact_roaming_slots == 0
    blocks = scenes.tripod_scene("tripod_coarse", config=scenes.robot_config().replace(
        preconditioner="block_jacobi"))
    assert blocks.body.contact_slots == 0


@pytest.mark.slow
def test_fine_robot_first_step_under_random_commands_converges():
    """tripod_fine's first step from rest under a random command touches with 46 nodes; with
    the coarse robot's 32 slots its 4 CG iterations left a relative residual of 0.38."""
    import jax
    import jax.numpy as jnp

    from tripod import fem

    sc = scenes.tripod_scene("tripod_fine", dtype=jnp.float32)
    u = jnp.asarray([10.3, 20.5, 15.7, 24.0, 9.2, 13.8, 14.8, 21.2, 3.6], jnp.float32)
    s1 = jax.jit(fem.step)(sc.body, sc.params, sc.settled, u)
    assert float(s1.diag.residual) < 1e-2
