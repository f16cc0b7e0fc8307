"""Every step reports how converged its linear solve is (``State.diag``): the relative CG
residual and the cables' remaining length error. Checked to shrink with the iteration count
(so it measures something), to stay under a stated bound on committed meshes at the default
4 iterations, and to reach the env metrics."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tripod import fem
from tripod.robot.scenes import LEG_MASS, leg_scene

#: the largest relative residual allowed after 20 steps of gravity and cable pulls at the
#: default 4 CG iterations (float32); measured values: experiments/solver_residuals.json
BOUNDS = {"leg_coarse": 1e-4, "leg_fine": 1e-3, "tripod_floor": 2e-2}


def _leg_run(mesh, cg, steps=20):
    cfg = fem.SimConfig(cg_iters=cg)
    sc = leg_scene(mesh, config=cfg, params=fem.Params.create(mass=LEG_MASS,
                                                              dtype=jnp.float32),
                   dtype=jnp.float32)
    u = jnp.zeros((steps, 3), jnp.float32).at[:, 0].set(jnp.linspace(0.0, 8.0, steps,
                                                                      dtype=jnp.float32))
    _, traj = jax.jit(fem.rollout)(sc.body, sc.params, fem.init_state(sc.body), u)
    return traj


@pytest.mark.compile_bound
@pytest.mark.parametrize("mesh,iters", [("leg_coarse", (1, 4, 16)), ("leg_fine", (1, 4))])
def test_residual_is_reported_bounded_and_shrinks_with_iterations(mesh, iters):
    res = [np.asarray(_leg_run(mesh, cg).diag.residual).max() for cg in iters]
    assert np.isfinite(res).all() and res[0] > 0
    # more iterations, smaller residual (the field measures the solve, not a constant)
    assert all(a > b for a, b in zip(res, res[1:], strict=False))
    assert res[iters.index(4)] < BOUNDS[mesh]


def test_cable_error_is_the_nonlinear_remainder_of_the_length_constraint():
    traj = _leg_run("leg_coarse", 4)
    err = np.asarray(traj.diag.cable_error)
    # a linearised constraint, met exactly: what is left is second order in the step (mm)
    assert np.isfinite(err).all() and 0 < err.max() < 0.05
    s0 = fem.init_state(leg_scene("leg_coarse").body)
    assert float(s0.diag.residual) == 0.0 and float(s0.diag.cable_error) == 0.0


@pytest.mark.compile_bound
def test_robot_on_the_smooth_floor_reports_its_residual_to_the_env_metrics(smooth_robot):
    from tripod.envs.walk import TripodWalk, WalkConfig

    sc = smooth_robot
    u = jnp.full((10, 9), 5.0, jnp.float32)
    _, traj = jax.jit(fem.rollout)(sc.body, sc.params, sc.settled, u)
    res = np.asarray(traj.diag.residual)
    assert np.isfinite(res).all() and 0 < res.max() < BOUNDS["tripod_floor"]
    env = TripodWalk(WalkConfig(friction_model="smooth"), scene=sc)
    st = jax.jit(env.step)(jax.jit(env.reset)(jax.random.PRNGKey(0)),
                           jnp.zeros(env.action_size))
    assert "solver_residual" in st.metrics
    assert 0 < float(st.metrics["solver_residual"]) < BOUNDS["tripod_floor"]


def _beyond_cone(contact, mu):
    """Σ max(0, |f_t| − μ fₙ) / Σ |f_t| per step from contact forces (…, N, 3), float64."""
    f = np.asarray(contact, np.float64)
    fn, ft = f[..., 2], np.linalg.norm(f[..., :2], axis=-1)
    return np.maximum(ft - mu * np.maximum(fn, 0.0), 0.0).sum(-1) / ft.sum(-1)


def test_friction_excess_is_the_friction_outside_coulombs_cone(smooth_robot):
    """``diag.friction_excess`` is the part of the floor friction outside each node's cone at
    its own normal force, recomputed here from the step's contact forces; on the smooth
    contact, legs jerked 0 ↔ 25 mm on alternate steps unload their feet within a step and
    push the friction out of the cone (the projected contact's 0: test_contact)."""
    sc = smooth_robot
    u = jnp.zeros((10, 9), jnp.float32).at[::2, :3].set(25.0).at[1::2, 3:6].set(25.0)
    # a program of its own, at the library's optimisation level: jit(fem.rollout) may hold
    # the LLVM -O0 program of the compile_bound test above for these shapes, and at -O0 the
    # fused element kernel's rollout reports an excess up to 1e-4 off its own forces (an
    # open finding: experiments/fused_o0_excess.py)
    roll = jax.jit(lambda *a: fem.rollout(*a))
    _, traj = roll(sc.body, sc.params, sc.settled, u)
    got = np.asarray(traj.diag.friction_excess)
    want = _beyond_cone(traj.contact, float(sc.params.friction))
    np.testing.assert_allclose(got, want, atol=1e-4)
    assert 0.01 < got.max() < 1.0
    # standing still (the same compiled rollout): the small friction that holds it is inside
    _, rest = roll(sc.body, sc.params, sc.settled, jnp.zeros_like(u))
    assert float(np.max(np.asarray(rest.diag.friction_excess))) < 1e-4


def test_clamped_beam_above_the_dense_limit_settles_to_its_sag_with_default_settings(
        jit_running):
    """A slender cantilever of 8,640 tetrahedra (6,027 dofs: above the dense preconditioner's
    limit, so the two-level one) under gravity with the default SimConfig (dt 0.01, implicit
    Euler): the tolerance mode ("auto" there) converges every solve, so the beam settles
    within 0.6 s, its residuals at the tolerance, and its tip sits at the Euler–Bernoulli sag
    times the linear tetrahedron's bending locking on this mesh (0.88 for 6×6 cells through
    the section, see test_elasticity). The coarse space is what makes that cheap: a fixed 16
    iterations follow the converged run, where block-Jacobi's left the tip at half its sag
    (experiments/precond/two-level-beam.json)."""
    from tripod.fem.mesh import box_mesh

    length, h, mass, E = 200.0, 20.0, 0.08, 15997.6155
    mesh = box_mesh(size=(length, h, h), cells=(40, 6, 6))
    body = fem.make_body(mesh, fixed="x0", config=fem.SimConfig(mass_mode="lumped"),
                         dtype=jnp.float32)
    assert not body.dense_precond and 3 * body.n_nodes > body.config.dense_max_dofs
    assert body.precond_coarse.shape == (3 * body.n_nodes, body.config.coarse_modes)
    p = fem.Params.create(mass=mass, E=E, dtype=jnp.float32)
    run = jit_running(fem.rollout, static_argnames="save_every")
    fin, traj = run(body, p, fem.init_state(body), jnp.zeros((60, 0)), save_every=10)
    tip_idx = mesh.node_set("x1")
    tip = np.asarray(traj.x)[:, tip_idx, 2].mean(1) - h / 2
    expected = -(mass * 9810.0 / length) * length**4 / (8 * E * h**4 / 12)
    assert tip[-1] / expected == pytest.approx(0.88, abs=0.04)
    assert abs(tip[-1] - tip[-2]) < 1e-3 * abs(expected)  # at rest: no slow swing
    assert float(jnp.max(traj.diag.residual)) <= 1.01e-4  # (float32)
    fixed = fem.make_body(mesh, fixed="x0", dtype=jnp.float32, config=fem.SimConfig(
        mass_mode="lumped", cg_tol=None, cg_iters=16))
    _, traj16 = run(fixed, p, fem.init_state(fixed), jnp.zeros((60, 0)), save_every=10)
    tip16 = np.asarray(traj16.x)[:, tip_idx, 2].mean(1) - h / 2
    np.testing.assert_allclose(tip16, tip, rtol=0.01)


@pytest.mark.compile_bound
def test_iteration_count_is_what_each_copy_needed():
    """``diag.cg_iterations``: the fixed count per solve (times the solves of the step), and in
    the tolerance mode, per copy, the first count at which that copy's relative residual met
    the tolerance: a fixed count of n reaches it and n − 1 does not, even when the copy ran in
    a batch whose other copy needed more."""
    sc = leg_scene("leg_coarse", params=fem.Params.create(mass=LEG_MASS, dtype=jnp.float32),
                   dtype=jnp.float32)
    # from a swinging, deformed state (at rest P is nearly A⁻¹ and CG stops at round-off early)
    ramp = jnp.zeros((10, 3), jnp.float32).at[:, 0].set(jnp.linspace(0.0, 8.0, 10,
                                                                      dtype=jnp.float32))
    s0, _ = jax.jit(fem.rollout)(sc.body, sc.params, fem.init_state(sc.body), ramp)
    u = jnp.array([[20.0, 10.0, 0.0], [8.0, 0.0, 0.0]], jnp.float32)  # a jump, and a hold

    def step(u, **cfg):
        body = sc.body.replace(config=dataclasses.replace(sc.body.config, **cfg))
        state = jax.tree_util.tree_map(lambda a: jnp.stack([a] * len(u)), s0)
        return jax.jit(fem.step_batch)(body, sc.params, state, u).diag

    d = step(u, cg_iters=4)
    np.testing.assert_array_equal(np.asarray(d.cg_iterations), [4.0, 4.0])
    d = step(u, cg_iters=4, newton_iters=2)  # a Newton correction is a second solve
    np.testing.assert_array_equal(np.asarray(d.cg_iterations), [8.0, 8.0])
    tol = 1e-4
    both = step(u, cg_iters=1, cg_tol=tol, cg_max_iters=300)
    n = np.asarray(both.cg_iterations).astype(int)
    assert np.all(np.asarray(both.residual) <= tol) and n[0] > n[1] > 1
    for i in range(2):
        alone = step(u[i:i + 1], cg_iters=1, cg_tol=tol, cg_max_iters=300)
        assert int(alone.cg_iterations[0]) == n[i]
        assert float(step(u[i:i + 1], cg_iters=int(n[i])).residual[0]) <= tol
        assert float(step(u[i:i + 1], cg_iters=int(n[i]) - 1).residual[0]) > tol
    # a tolerance below float32 round-off ends where CG stalls, not at the cap (10⁹ trips of
    # the loop would hang the step)
    tiny = step(u, cg_iters=1, cg_tol=1e-12, cg_max_iters=10**9)
    assert np.all(np.asarray(tiny.residual) < 1e-5)
    assert np.all(np.asarray(tiny.cg_iterations) < 50)
