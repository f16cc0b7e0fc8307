"""Cable actuation of the leg: bending direction and curvature, pure shortening, exact lengths,
pull-only slack."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tripod import fem
from tripod.fem import cables as cab
from tripod.fem import operators
from tripod.robot.scenes import LEG_MASS, leg_scene, tip_rotation_angle

OFFSET, SHORTEN, STEPS = 23.0, 4.0, 120


@pytest.fixture(scope="module")
def scenes():
    out = {m: leg_scene(config=fem.SimConfig(cable_mode=m)) for m in ("two_sided", "pull_only")}
    return out


def _settle(scene, u, params=None, steps=STEPS):
    b = scene.body
    controls = jnp.tile(jnp.asarray(u, b.rest_x.dtype), (steps, 1))
    final, _ = jax.jit(lambda s, c: fem.rollout(b, params or scene.params, s, c))(
        fem.init_state(b), controls)
    return final


def _lengths(body, x):
    length, _ = cab.lengths_and_tangents(operators.to_internal(x[None]), body.cable_nodes,
                                         body.cable_w, body.cable_seg)
    return np.asarray(length[:, 0])


@pytest.mark.compile_bound
@pytest.mark.parametrize("mode", ["two_sided", "pull_only"])
def test_one_cable_bends_toward_it_with_beam_curvature(scenes, mode):
    sc = scenes[mode]
    b = sc.body
    fin = _settle(sc, [SHORTEN, 0.0, 0.0])
    tip = np.asarray(sc.tip(fin.x) - sc.tip(b.rest_x))
    direction = np.radians(90.0)  # cable c090 sits at +y of the axis
    lateral = tip[:2] @ np.array([np.cos(direction), np.sin(direction)])
    assert lateral > 5.0 and abs(tip[:2] @ np.array([1.0, 0.0])) < 0.05 * lateral
    idx = b.node_set("leg_tip")
    theta = tip_rotation_angle(np.asarray(b.rest_x)[idx], np.asarray(fin.x)[idx])
    # Beam kinematics: cable lengths change by L(ε − κ r cos(θ_i − φ)). The other two cables
    # (outside the bend, taut in both modes) hold their length, so ε = −κ r / 2 and
    # κ = 2 s / (3 r L): tip rotation κ L = 2 s / (3 r). (The naive s / (r L) ignores them.)
    # Measured: 0.90 of this on leg_coarse and 0.84 on leg_fine with 12 mm anchors (0.87 and
    # 0.62 with SOFA's single-element anchors): the rest is local compression of the material
    # around the cable, which runs 2 mm under the surface.
    expected = 2 * SHORTEN / (3 * OFFSET)
    assert abs(theta / expected - 1) < 0.15, (theta, expected)
    np.testing.assert_allclose(_lengths(b, fin.x) - np.asarray(b.cable_rest),
                               [-SHORTEN, 0.0, 0.0], atol=1e-3)
    assert np.all(np.asarray(fin.tension) > 0)


def test_three_cables_shorten_without_bending(scenes):
    sc = scenes["two_sided"]
    b = sc.body
    fin = _settle(sc, [SHORTEN] * 3)
    tip = np.asarray(sc.tip(fin.x) - sc.tip(b.rest_x))
    idx = b.node_set("leg_tip")
    theta = tip_rotation_angle(np.asarray(b.rest_x)[idx], np.asarray(fin.x)[idx])
    assert theta < 0.03 * (2 * SHORTEN / (3 * OFFSET))
    assert np.hypot(*tip[:2]) < 0.05 * SHORTEN
    assert abs(tip[2] / SHORTEN - 1) < 0.15, tip  # the cable span shortens by s (0.89 s seen)
    np.testing.assert_allclose(_lengths(b, fin.x) - np.asarray(b.cable_rest), [-SHORTEN] * 3,
                               atol=1e-3)


@pytest.mark.compile_bound
def test_pull_only_cable_goes_slack_under_compression(scenes):
    """Load that shortens the leg (gravity reversed, 20 g): two-sided cables push to hold their
    length, pull-only cables carry no force and get shorter than their rest length."""
    p = fem.Params.create(mass=LEG_MASS, gravity=(0.0, 0.0, 20 * 9810.0))
    two = _settle(scenes["two_sided"], [0.0] * 3, params=p, steps=60)
    pull = _settle(scenes["pull_only"], [0.0] * 3, params=p, steps=60)
    b = scenes["two_sided"].body
    assert np.all(np.asarray(two.tension) < -1000.0)
    np.testing.assert_allclose(_lengths(b, two.x), np.asarray(b.cable_rest), atol=1e-6)
    np.testing.assert_array_equal(np.asarray(pull.tension), 0.0)
    assert np.all(_lengths(b, pull.x) - np.asarray(b.cable_rest) < -0.02)


@pytest.mark.compile_bound
def test_force_mode_tension_bends_like_displacement(scenes):
    """Force control: commanding the tension found by displacement control reproduces its
    bend (same equilibrium, other cables slack in force mode so only the sign is compared)."""
    sc = leg_scene(config=fem.SimConfig(cable_mode="force"))
    fin = _settle(sc, [1.0e5, 0.0, 0.0])
    tip = np.asarray(sc.tip(fin.x) - sc.tip(sc.body.rest_x))
    assert tip[1] > 3.0
    np.testing.assert_allclose(np.asarray(fin.tension), [1.0e5, 0, 0])


def test_embedding_reproduces_polyline(scenes):
    b = scenes["two_sided"].body
    mesh = scenes["two_sided"].mesh
    pts = cab.cable_points(operators.to_internal(b.rest_x[None]), b.cable_nodes, b.cable_w)
    for i, name in enumerate(b.cable_names):
        want = mesh.cables[name]
        got = np.asarray(pts[:, i, : len(want), 0]).T
        np.testing.assert_allclose(got, want, atol=1e-8)
        assert abs(float(b.cable_rest[i]) - 157.5) < 1e-6


@pytest.mark.compile_bound
def test_actuator_force_limit_holds_the_tension_at_the_limit():
    """A cable asked for more than the actuator can pull stops at the limit: tension equals
    the limit and the length falls short; a weaker limit leaves it shorter still."""
    free = leg_scene()
    full = _settle(free, [6.0, 0.0, 0.0])
    t_full = float(full.tension[0])
    got = {}
    for frac in (0.5, 0.25):
        sc = leg_scene(config=fem.SimConfig(max_cable_tension=frac * t_full))
        fin = _settle(sc, [6.0, 0.0, 0.0])
        assert float(fin.tension[0]) == pytest.approx(frac * t_full, rel=1e-6)
        got[frac] = float(sc.body.cable_rest[0]) - _lengths(sc.body, fin.x)[0]
    # shortening below the command, monotone in the limit (the cable is near-linear here)
    assert 0.0 < got[0.25] < got[0.5] < 6.0
    assert got[0.5] == pytest.approx(0.5 * 6.0, rel=0.1)
