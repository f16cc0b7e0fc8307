"""Time stepping: jit == eager, vmap == loop, gradients == finite differences, conservation laws,
energy behaviour, Newton/explicit options, clear errors on bad input."""

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tripod import fem
from tripod.fem import pipeline as pl
from tripod.fem import xla
from tripod.fem.mesh import box_mesh
from tripod.robot.scenes import LEG_MASS, leg_scene


@pytest.fixture(scope="module")
def leg32():
    return leg_scene(config=fem.SimConfig(cg_iters=3), dtype=jnp.float32)


@pytest.fixture(scope="module")
def leg64():
    return leg_scene(config=fem.SimConfig(cg_iters=3))


def _controls(steps, c=3, scale=3.0, seed=0):
    rng = np.random.default_rng(seed)
    return jnp.asarray(rng.uniform(0, scale, size=(steps, c)))


@pytest.mark.compile_bound
def test_jit_equals_eager(leg32):
    b, p = leg32.body, leg32.params
    s = fem.init_state(b)
    u = jnp.asarray([2.0, 0.5, 0.0], jnp.float32)
    eager = s
    for _ in range(3):
        eager = fem.step(b, p, eager, u)
    jitted = s
    f = jax.jit(fem.step)
    for _ in range(3):
        jitted = f(b, p, jitted, u)
    assert eager.x.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(jitted.x), np.asarray(eager.x), atol=2e-3)
    np.testing.assert_allclose(np.asarray(jitted.tension), np.asarray(eager.tension), rtol=2e-3)


@pytest.mark.compile_bound
def test_vmap_and_batch_equal_python_loop(leg32):
    b = leg32.body
    n = 4
    es = jnp.asarray([12000.0, 16000.0, 20000.0, 24000.0], jnp.float32)
    params = fem.Params.create(mass=LEG_MASS, dtype=jnp.float32).replace(E=es)
    u = jnp.asarray(np.random.default_rng(1).uniform(0, 4, (n, 3)), jnp.float32)
    s0 = fem.init_state(b)
    batch = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n,) + a.shape), s0)
    step_b = jax.jit(fem.step_batch)
    p_axes = fem.Params(E=0, nu=None, mass=None, alpha=None, beta=None, gravity=None,
                        friction=None)
    step_v = jax.jit(jax.vmap(fem.step, in_axes=(None, p_axes, 0, 0)))
    step_1 = jax.jit(fem.step)
    sb, sv = batch, batch
    loop = [s0] * n
    for _ in range(3):
        sb = step_b(b, params, sb, u)
        sv = step_v(b, params, sv, u)
        loop = [step_1(b, params.replace(E=es[i]), loop[i], u[i]) for i in range(n)]
    xs = np.stack([np.asarray(s.x) for s in loop])
    np.testing.assert_allclose(np.asarray(sb.x), xs, atol=2e-3)
    np.testing.assert_allclose(np.asarray(sv.x), xs, atol=2e-3)
    # different stiffness → different bending: the per-copy parameters were really used
    assert float(jnp.abs(sb.x[0] - sb.x[3]).max()) > 0.05


def test_element_layouts_compute_the_same_step_and_tangent(leg64, jit_once):
    """``SimConfig.element_layout`` changes the schedule, not the result: 16 copies (where
    "auto" switches to planes) stepped with stacked and with planes element fields agree to
    round-off, and so do their forward-mode tangents in E (float64)."""
    n = 16
    u = jnp.asarray(np.random.default_rng(2).uniform(0, 4, (n, 3)))
    batch = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (n,) + a.shape),
                                   fem.init_state(leg64.body))
    out = {}
    for layout in ("stacked", "planes"):
        sc = leg_scene(leg64.mesh, config=fem.SimConfig(cg_iters=3, element_layout=layout))

        def moved(E, sc=sc):
            return fem.step_batch(sc.body, sc.params.replace(E=E), batch, u).x

        out[layout] = jit_once(lambda E, f=moved: jax.jvp(f, (E,), (jnp.ones_like(E),)))(
            leg64.params.E)
    (x_s, dx_s), (x_p, dx_p) = out["stacked"], out["planes"]
    np.testing.assert_allclose(np.asarray(x_p), np.asarray(x_s), rtol=0, atol=1e-9)
    scale = float(jnp.max(jnp.abs(dx_s)))
    assert scale > 0
    np.testing.assert_allclose(np.asarray(dx_p), np.asarray(dx_s), rtol=0, atol=1e-8 * scale)
    with pytest.raises(ValueError, match="element_layout"):
        fem.SimConfig(element_layout="rows")


def _tip_loss(scene, steps=10):
    b = scene.body
    idx = jnp.asarray(b.node_set(scene.readout))
    command = jnp.ones((steps, 1)) * jnp.asarray([1.0, 0.3, 0.0])
    v0 = (b.rest_x[:, 2:3] / -175.0) * jnp.asarray([0.0, 2000.0, 0.0])  # a swing of the tip

    def loss(E, nu, a, mass, swing):
        p = fem.Params.create(E=E, nu=nu, mass=mass)
        fin, _ = fem.rollout(b, p, fem.init_state(b, v=v0 * swing), a * command)
        tip = fin.x[idx].mean(0)
        return tip[1] + 0.3 * tip[2]

    return loss


def test_gradients_match_central_differences_float64(leg64, jit_once):
    """d(tip)/d(E, ν, cable input, mass, initial velocity) through a 10-step rollout from a
    swinging start, central FD in float64. One compiled gradient for all five: the initial
    state's derivative flows through the same scan as the parameters'. (The held cables damp
    the swing: its derivative is ~1e-3 mm, still ~1e6× the differences' round-off.)"""
    loss = jit_once(_tip_loss(leg64))
    args = [20000.0, 0.12, 2.0, 0.2, 1.0]  # away from the preconditioner's nominal values
    grads = jit_once(jax.grad(_tip_loss(leg64), argnums=(0, 1, 2, 3, 4)))(*args)
    for i, g in enumerate(grads):
        h = 1e-5 * abs(args[i])
        up, dn = list(args), list(args)
        up[i] += h
        dn[i] -= h
        fd = (float(loss(*up)) - float(loss(*dn))) / (2 * h)
        assert abs(float(g)) > 0
        assert abs(float(g) - fd) <= 1e-4 * abs(fd), (i, float(g), fd)


@pytest.fixture(scope="module")
def free_block():
    return box_mesh(size=(40.0, 20.0, 20.0), cells=(4, 2, 2))


def _energy(body, p, s):
    return float(pl.kinetic_energy(body, p, s.v) + pl.potential_energy(body, p, s.x))


def _at(traj, k):
    return jax.tree_util.tree_map(lambda a: a[k], traj)


def _spin(mesh, scale=200.0):
    c = mesh.nodes.mean(0)
    w = np.array([0.0, 0.0, 1.0]) * scale / 40.0
    v = np.cross(w, mesh.nodes - c) + np.array([30.0, 0.0, 0.0])
    v[mesh.node_set("x1"), 0] += 100.0  # plus a stretch to excite elastic modes
    return jnp.asarray(v)


@pytest.mark.compile_bound
def test_momentum_conserved_without_gravity(free_block):
    """Internal forces sum to zero and the element tangent is translation invariant."""
    for integ, kw in (("implicit", {}), ("explicit", {"substeps": 200})):
        body = fem.make_body(free_block, config=fem.SimConfig(integrator=integ, cg_iters=8,
                                                              **kw))
        p = fem.Params.create(mass=0.05, gravity=(0, 0, 0))
        s0 = fem.init_state(body, v=_spin(free_block))
        fin, _ = fem.rollout(body, p, s0, jnp.zeros((30, 0)))
        mom0 = np.asarray(s0.v).mean(0)
        mom1 = np.asarray(fin.v).mean(0)
        np.testing.assert_allclose(mom1, mom0, atol=1e-6 * np.abs(mom0).max())


@pytest.mark.compile_bound
def test_warped_tangent_conserves_linear_and_angular_momentum(free_block):
    """The warped matrix R K0 Rᵀ of a free body, projected off its rigid modes, leaves the
    linearised step's momenta to the forces: with polar rotations (torque-free corotational
    forces) a spinning, stretched block keeps Σ m v and Σ m x × v over 30 steps (to 1e-13).
    Unprojected, it changed them by 4e-5 and 8e-5 here (with the default Gram–Schmidt frames
    by 17 % and 32 %)."""
    body = fem.make_body(free_block, config=fem.SimConfig(tangent="warped", rotation="polar",
                                                          cg_iters=8))
    p = fem.Params.create(mass=0.05, gravity=(0, 0, 0))
    s0 = fem.init_state(body, v=_spin(free_block))
    fin, _ = fem.rollout(body, p, s0, jnp.zeros((30, 0)))
    m = np.asarray(body.mass_w)[:, None]

    def momenta(s):
        x, v = np.asarray(s.x), np.asarray(s.v)
        return (m * v).sum(0), (m * np.cross(x, v)).sum(0)

    (lin0, ang0), (lin1, ang1) = momenta(s0), momenta(fin)
    np.testing.assert_allclose(lin1, lin0, atol=1e-9 * np.abs(lin0).max())
    np.testing.assert_allclose(ang1, ang0, atol=1e-9 * np.abs(ang0).max())
    assert np.abs(np.asarray(fin.x) - np.asarray(s0.x)).max() > 10.0  # it moved


def test_explicit_conserves_energy_implicit_dissipates(free_block):
    p = fem.Params.create(mass=0.05, gravity=(0, 0, 0))
    v0 = _spin(free_block)
    # With polar rotations the corotational force is the exact gradient of its energy
    # (McAdams et al. 2011); SOFA's Gram–Schmidt frame is not, and drifts ~2 % here.
    expl = fem.make_body(free_block, config=fem.SimConfig(integrator="explicit", dt=1e-3,
                                                          substeps=100, rotation="polar"))
    impl = fem.make_body(free_block, config=fem.SimConfig(dt=1e-3, cg_iters=10))
    s = fem.init_state(expl, v=v0)
    e0 = _energy(expl, p, s)
    _, traj = fem.rollout(expl, p, s, jnp.zeros((100, 0)), save_every=10)
    e_expl = [_energy(expl, p, _at(traj, k)) for k in range(10)]
    assert max(abs(e / e0 - 1) for e in e_expl) < 0.01
    _, traj = fem.rollout(impl, p, fem.init_state(impl, v=v0), jnp.zeros((100, 0)),
                          save_every=10)
    e_impl = [_energy(impl, p, _at(traj, k)) for k in range(10)]
    assert e_impl[-1] < 0.9 * e0  # backward Euler's numerical damping
    assert all(b <= a * (1 + 1e-6) for a, b in zip(e_impl, e_impl[1:], strict=False))


@pytest.mark.compile_bound
def test_newton_iterations_converge_to_same_equilibrium(leg64):
    base = leg64
    newton = leg_scene(config=fem.SimConfig(newton_iters=3, cg_iters=3, tangent="element"))
    u = jnp.tile(jnp.asarray([3.0, 0.0, 1.0]), (80, 1))
    a, _ = fem.rollout(base.body, base.params, fem.init_state(base.body), u)
    b, _ = fem.rollout(newton.body, newton.params, fem.init_state(newton.body), u)
    np.testing.assert_allclose(np.asarray(a.x), np.asarray(b.x), atol=1e-4)


@pytest.mark.compile_bound
def test_stable_for_10x_softer_and_stiffer_material():
    for factor in (0.1, 10.0):
        sc = leg_scene()
        p = sc.params.replace(E=sc.params.E * factor)
        controls = jnp.tile(jnp.asarray([5.0, 0.0, 0.0]), (100, 1))
        fin, _ = jax.jit(fem.rollout)(sc.body, p, fem.init_state(sc.body), controls)
        assert bool(jnp.all(jnp.isfinite(fin.x)))
        assert float(jnp.abs(fin.v).max()) < 1.0  # settled
        assert float(fem.min_volume_ratio(sc.body, fin.x)) > 0


# ---------------------------------------------------------------------------- bad input


def test_bad_actions_raise(leg64):
    b, p = leg64.body, leg64.params
    s = fem.init_state(b)
    with pytest.raises(ValueError, match="NaN"):
        fem.step(b, p, s, jnp.asarray([1.0, jnp.nan, 0.0]))
    with pytest.raises(ValueError, match="shape"):
        fem.step(b, p, s, jnp.zeros(4))
    with pytest.raises(ValueError, match="step 2"):
        fem.rollout(b, p, s, jnp.zeros((5, 3)).at[2, 1].set(jnp.inf))
    with pytest.raises(ValueError, match="shape"):
        fem.init_state(b, x=jnp.zeros((3, 3)))


@pytest.mark.parametrize("kw, msg", [(dict(E=-1.0), "positive"), (dict(nu=0.5), "Poisson"),
                                     (dict(nu=0.7), "Poisson"), (dict(mass=0.0), "mass"),
                                     (dict(E=float("nan")), "finite")])
def test_bad_parameters_raise(kw, msg):
    with pytest.raises(ValueError, match=msg):
        fem.Params.create(**kw)


def test_bad_config_and_names_raise(leg64):
    with pytest.raises(ValueError, match="tangent"):
        fem.SimConfig(tangent="magic")
    with pytest.raises(ValueError, match="cg_iters"):
        fem.SimConfig(cg_iters=0)
    mesh = leg64.mesh
    with pytest.raises(KeyError, match="leg_top"):
        fem.make_body(mesh, fixed="no_such_set")
    with pytest.raises(KeyError, match="c090"):
        fem.make_body(mesh, cables=["c045"])
    with pytest.raises(ValueError, match="contains no nodes"):
        fem.make_body(mesh, fixed={"box": ([1e3] * 3, [2e3] * 3)})


def test_divergence_is_reported():
    traj = fem.State(x=jnp.asarray([[[0.0, 0, 0]], [[jnp.nan, 0, 0]]]), v=jnp.zeros((2, 1, 3)),
                     t=jnp.zeros(2), tension=jnp.zeros((2, 0)), contact=jnp.zeros((2, 1, 3)))
    with pytest.raises(fem.SimulationError, match="step 1"):
        fem.check_finite(traj)


@pytest.mark.parametrize("n", [3, 12, 30, 36, 72, 96])
def test_lower_triangular_inverse_matches_numpy(n):
    """The contact-slot factor's triangular inverse (closed-form 3×3 blocks merged level by
    level; 30, 36 and 72 leave blocks of unequal sizes to merge) against numpy, float64, for
    two matrices at once."""
    from tripod.fem.precond import lower_inverse as _lower_inverse

    rng = np.random.default_rng(n)
    low = np.tril(rng.normal(size=(2, n, n))) + 3.0 * np.eye(n)
    got = np.asarray(_lower_inverse(jnp.asarray(low, jnp.float64)))
    np.testing.assert_allclose(got, np.linalg.inv(low), atol=1e-12)
    with pytest.raises(ValueError, match="multiple of 3"):
        _lower_inverse(jnp.zeros((1, 4, 4)))


def test_materialise_is_the_identity_with_identity_derivative():
    """The fusion-boundary helper returns its inputs unchanged (NaN and inf included), under jit
    and vmap, and differentiates as the identity."""
    a = jnp.asarray([[1.0, -2.0], [np.inf, 3.5]])
    b = jnp.asarray([np.nan, 4.0])
    for fn in (xla.materialise, jax.jit(xla.materialise)):
        out = fn((a, {"b": b}))
        np.testing.assert_array_equal(np.asarray(out[0]), np.asarray(a))
        np.testing.assert_array_equal(np.asarray(out[1]["b"]), np.asarray(b))
    nan_first = jnp.asarray([np.nan, 1.0])  # trip count 0: values still pass through
    np.testing.assert_array_equal(np.asarray(xla.materialise((nan_first,))[0]),
                                  np.asarray(nan_first))
    x = jnp.asarray([0.5, -1.5, 2.0])
    np.testing.assert_allclose(np.asarray(jax.vmap(lambda r: xla.materialise((r,))[0])(
        jnp.stack([x, 2 * x]))), np.asarray(jnp.stack([x, 2 * x])))
    g = jax.grad(lambda y: jnp.sum(xla.materialise((y ** 2,))[0] * x))(x)
    np.testing.assert_allclose(np.asarray(g), np.asarray(2 * x * x))


def _ynnpack_reductions(hlo: str):
    """Output sizes of the reductions inside YNNPACK fusions of compiled HLO text."""
    comps = {m.group(1): m.group(2) for m in re.finditer(
        r"^(%[\w.\-]+) \([^\n]*\) -> [^\n]* \{\n(.*?)\n\}", hlo, re.S | re.M)}
    sizes = []
    for line in hlo.splitlines():
        if "__ynn_fusion" in line and " fusion(" in line:
            body = comps.get(re.search(r"calls=(%[\w.\-]+)", line).group(1), "")
            for shape in re.findall(r"= f32\[([\d,]*)\]\S* reduce\(", body):
                sizes.append(int(np.prod([int(d) for d in shape.split(",") if d])))
    return sizes


@pytest.mark.compile_bound
def test_the_robots_step_has_no_reduction_fusion_over_a_leading_axis(smooth_robot, jit_running):
    """No YNNPACK reduction fusion of the robot's compiled step (smooth floor, cables, XLA's
    default code generator) reduces into more than 16 values per copy. Those were sums over a
    leading axis of a copies-minor array (the components of a (3, N, B) field, a cable point's
    embedding nodes), which XLA CPU ran 20–300× slower than the same sums written as explicit
    adds (:mod:`tripod.fem.xla`); on the tree before that rewrite this finds 14 of them
    (outputs (396, B), (9, 11, 3, B), …). Not a timing: the compiled program's structure."""
    sc, b = smooth_robot, 16
    state = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (b,) + a.shape), sc.settled)
    u = jnp.zeros((b, sc.body.n_cables), jnp.float32)
    hlo = jit_running(lambda s, c: fem.step_batch(sc.body, sc.params, s, c)).lower(
        state, u).compile().as_text()
    sizes = _ynnpack_reductions(hlo)
    if not sizes:  # another jaxlib or CPU without YNNPACK fusions: nothing to check
        pytest.skip("XLA made no YNNPACK reduction fusion of the step")
    assert max(sizes) <= 16 * b, sorted(sizes)[-5:]
