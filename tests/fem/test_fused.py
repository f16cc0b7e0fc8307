"""The fused element kernel (``SimConfig(element_kernel="fused")``, a C++ custom call on CPU)
against the XLA kernel it replaces: the same products and elastic gradients to float32
round-off, the same steps, the same gradients, and used where it is asked for."""

import functools
import os
import shutil

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tripod import fem
from tripod.fem import cables as cab
from tripod.fem import contact as con
from tripod.fem import elements as el
from tripod.fem import fused, operators, precond
from tripod.fem.mesh import box_mesh
from tripod.robot.scenes import leg_scene

pytestmark = pytest.mark.skipif(
    shutil.which(os.environ.get("CXX") or "g++") is None, reason="no C++ compiler")


@pytest.fixture(scope="module", autouse=True)
def _kernel_dir(tmp_path_factory):
    """Builds into a temporary folder (the default is the user's cache); a host whose
    compiler cannot build it (too old for C++17, say) skips with the compiler's message."""
    old = os.environ.get("TRIPOD_KERNEL_DIR")
    os.environ["TRIPOD_KERNEL_DIR"] = str(tmp_path_factory.mktemp("kernels"))
    try:
        try:
            fused.load()
        except fused.FusedKernelError as e:
            pytest.skip(f"the fused kernel does not build here: {e}")
        yield
    finally:
        if old is None:
            os.environ.pop("TRIPOD_KERNEL_DIR")
        else:
            os.environ["TRIPOD_KERNEL_DIR"] = old


def _deformed(body, copies, seed=0):
    """Positions, rotations, directions and Lamé parameters for ``copies`` deformed copies."""
    rng = np.random.default_rng(seed)
    n = body.n_nodes
    rest = np.asarray(body.rest_x, np.float64).T[:, :, None]
    x = jnp.asarray(rest + rng.normal(0.0, 2.0, (3, n, copies)), jnp.float32)
    xe = el.gather_elements(x, body.tets)
    Q = el.rotations(el.grad_field(xe, body.grad_n), xe, body.rest_frame, "large")
    p = jnp.asarray(rng.normal(0.0, 1.0, (3, n, copies)), jnp.float32)
    lam, mu = el.lame(jnp.asarray(rng.uniform(1e4, 2e4, copies), jnp.float32),
                      jnp.float32(0.3))
    return x, Q, p, lam, mu


def _xla(body, subtract_identity):
    return functools.partial(el.element_product, n_nodes=body.n_nodes, planes_=False,
                             subtract_identity=subtract_identity)


@pytest.mark.parametrize("copies", [3, 70])
def test_fused_products_equal_the_xla_kernel(copies):
    body = leg_scene(dtype=jnp.float32).body
    x, Q, p, lam, mu = _deformed(body, copies)
    geom = (body.tets, body.grad_n, body.vol)
    for arg, shift in ((p, 0.0), (x, 1.0)):
        xla = _xla(body, shift == 1.0)
        want = np.asarray(jax.jit(xla)(arg, Q, lam, mu, *geom))
        got = np.asarray(jax.jit(lambda a, Q, lam, mu, xla=xla, shift=shift: fused.corot_product(
            xla, a, Q, lam, mu, *geom, shift))(arg, Q, lam, mu))
        scale = np.abs(want).max()
        assert scale > 0
        np.testing.assert_allclose(got, want, atol=2e-6 * scale)


def test_a_vmap_folds_into_one_call_and_equals_the_loop():
    """A vmap over S of B copies runs one call of S·B copies (not S calls) with each copy's
    own product; nested vmaps and unmapped arguments fold the same way."""
    body = leg_scene(dtype=jnp.float32).body
    geom = (body.tets, body.grad_n, body.vol)
    xla = _xla(body, False)
    sets = [_deformed(body, 2, seed) for seed in range(6)]
    Q = jnp.stack([d[1] for d in sets]).reshape((2, 3) + sets[0][1].shape)
    p = jnp.stack([d[2] for d in sets]).reshape((2, 3) + sets[0][2].shape)
    mu = jnp.stack([d[4] for d in sets]).reshape(2, 3, 2)
    lam = sets[0][3]  # shared by all: unmapped

    def f(p, Q, mu):
        return fused.corot_product(xla, p, Q, lam, mu, *geom, 0.0)

    one = jax.jit(f)
    want = np.stack([np.stack([np.asarray(one(p[i, j], Q[i, j], mu[i, j])) for j in range(3)])
                     for i in range(2)])
    scale = np.abs(want).max()
    batched = jax.jit(jax.vmap(jax.vmap(f)))
    np.testing.assert_allclose(np.asarray(batched(p, Q, mu)), want, atol=1e-6 * scale)
    hlo = batched.lower(p, Q, mu).as_text()
    assert hlo.count(fused.TARGET) == 1 and "while" not in hlo
    shared_p = jax.jit(jax.vmap(f, in_axes=(None, 0, 0)))(p[0, 0], Q[0], mu[0])
    np.testing.assert_allclose(np.asarray(shared_p[2]),
                               np.asarray(one(p[0, 0], Q[0, 2], mu[0, 2])), atol=1e-6 * scale)


def _rotation_args(body, x):
    return x, body.tets, body.rest_frame, body.vol / 4.0, body.node_vol_inv


@pytest.mark.parametrize("copies", [3, 70, 72])
def test_fused_rotations_and_frames_equal_the_xla_pass(copies):
    """Blocks of 64 copies, a tail block, and the aligned (non-temporal) and unaligned
    stores of the rotations."""
    body = leg_scene(dtype=jnp.float32).body
    x = _deformed(body, copies)[0]
    args = _rotation_args(body, x)
    want = jax.jit(precond.large_rotations_and_frames)(*args)
    got = jax.jit(lambda *a: fused.rotations_and_frames(
        precond.large_rotations_and_frames, *a))(*args)
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), atol=2e-6)
    Q = np.asarray(got[0])  # rotations: QᵀQ = I
    np.testing.assert_allclose(np.einsum("cae,cbe->abe", Q[..., 0], Q[..., 0]),
                               np.broadcast_to(np.eye(3)[..., None], (3, 3, Q.shape[2])),
                               atol=2e-6)


def test_a_vmap_of_the_rotations_folds_into_one_call_and_equals_the_loop():
    body = leg_scene(dtype=jnp.float32).body
    x = jnp.stack([_deformed(body, 2, seed)[0] for seed in range(6)]).reshape(
        (2, 3, 3, body.n_nodes, 2))

    def f(x):
        return fused.rotations_and_frames(precond.large_rotations_and_frames,
                                          *_rotation_args(body, x))

    one = jax.jit(f)
    batched = jax.jit(jax.vmap(jax.vmap(f)))
    got = batched(x)
    for i in range(2):
        for j in range(3):
            for g, w in zip(got, one(x[i, j]), strict=True):
                np.testing.assert_allclose(np.asarray(g[i, j]), np.asarray(w), atol=1e-6)
    hlo = batched.lower(x).as_text()
    assert hlo.count(fused.ROTATIONS_TARGET) == 1 and "while" not in hlo


def _scene(kernel):
    return leg_scene(config=fem.SimConfig(cg_iters=3, element_kernel=kernel),
                     dtype=jnp.float32)


def test_fused_step_follows_the_xla_step_and_has_its_gradient():
    ref, fus = _scene("xla"), _scene("fused")
    controls = jnp.asarray(np.random.default_rng(1).uniform(0, 4, (8, 3)), jnp.float32)

    def tip(sc, E):
        s = fem.init_state(sc.body)
        final, _ = fem.rollout(sc.body, sc.params.replace(E=E), s, controls)
        return jnp.sum(sc.tip(final.x))

    E = jnp.float32(15997.6)
    (v_ref, g_ref), (v_fus, g_fus) = (jax.jit(jax.value_and_grad(lambda e, sc=sc: tip(sc, e)))(E)
                                      for sc in (ref, fus))
    assert abs(float(v_fus) - float(v_ref)) <= 1e-5 * abs(float(v_ref))
    assert float(g_ref) != 0.0
    assert abs(float(g_fus) - float(g_ref)) <= 1e-4 * abs(float(g_ref))


def test_the_custom_call_is_in_the_step_only_where_asked_for():
    def hlo(sc, dtype=jnp.float32):
        s = fem.init_state(sc.body)
        u = jnp.zeros((3,), dtype)
        return jax.jit(fem.step).lower(sc.body, sc.params, s, u).as_text()

    targets = (fused.TARGET, fused.ROTATIONS_TARGET, fused.SCATTER_TARGET, fused.DOT_TARGET,
               fused.CHOL_TARGET, fused.SOLVE_TARGET)
    on, off = hlo(_scene("fused")), hlo(_scene("xla"))
    assert all(t in on for t in targets) and not any(t in off for t in targets)
    f64 = leg_scene(config=fem.SimConfig(cg_iters=3, element_kernel="fused"))  # float64
    assert f64.body.rest_x.dtype == jnp.float64
    assert not any(t in hlo(f64, jnp.float64) for t in targets)


def test_a_missing_compiler_and_a_bad_setting_are_named(monkeypatch):
    monkeypatch.delenv("CXX", raising=False)
    monkeypatch.setattr(shutil, "which", lambda name: None)
    with pytest.raises(fused.FusedKernelError, match="C\\+\\+ compiler"):
        fused._compiler()
    with pytest.raises(ValueError, match="element_kernel"):
        fem.SimConfig(element_kernel="cuda")


def test_auto_runs_the_fused_kernel_where_it_builds_and_xla_where_not(monkeypatch, tmp_path):
    def hlo():
        sc = leg_scene(config=fem.SimConfig(cg_iters=3), dtype=jnp.float32)  # "auto"
        s = fem.init_state(sc.body)
        # a new function each time: the kernel is chosen when the step is traced
        return jax.jit(lambda *a: fem.step(*a)).lower(
            sc.body, sc.params, s, jnp.zeros((3,), jnp.float32)).as_text()

    assert fem.SimConfig().element_kernel == "auto"
    assert fused.resolve("auto") == "fused" and fused.TARGET in hlo()
    monkeypatch.setenv("CXX", str(tmp_path / "no-such-c++"))
    monkeypatch.setenv("TRIPOD_KERNEL_DIR", str(tmp_path / "kernels"))
    fused.load.cache_clear()
    fused.available.cache_clear()
    try:
        with pytest.warns(RuntimeWarning, match="XLA element kernel.*no-such-c"):
            assert fused.resolve("auto") == "xla"
        assert fused.TARGET not in hlo()
        assert fused.resolve("xla") == "xla" and fused.resolve("fused") == "fused"
        with pytest.raises(fused.FusedKernelError, match="no-such-c"):
            fused.load()
    finally:
        fused.load.cache_clear()
        fused.available.cache_clear()


def _spd(copies, n, seed=0, dtype=np.float32):
    """``copies`` symmetric positive definite (n, n) matrices, condition numbers ~10–100."""
    a = np.random.default_rng(seed).normal(size=(copies, n, n))
    return (a @ np.swapaxes(a, 1, 2) / n + 0.05 * np.eye(n)).astype(dtype)


@pytest.mark.parametrize("copies, n", [(21, 72), (8, 96), (3, 15)])
def test_fused_cholesky_inverse_is_the_inverse_factor(copies, n):
    """Whole blocks of eight copies with 8 × 8 tiles, a tail block (21 = 8 + 8 + 5), and a
    size that is no multiple of 8: X = L⁻¹ with L lower triangular, so X W Xᵀ = I (float64
    check), equal to LAPACK's factor inverted (the XLA path) to float32 round-off."""
    w = _spd(copies, n)
    got = np.asarray(jax.jit(lambda w: fused.cholesky_inverse(
        precond.cholesky_lower_inverse, w))(jnp.asarray(w)), np.float64)
    assert np.all(np.triu(got, 1) == 0.0)
    eye = np.broadcast_to(np.eye(n), w.shape)
    np.testing.assert_allclose(got @ w.astype(np.float64) @ np.swapaxes(got, 1, 2), eye,
                               atol=5e-4)
    want = np.asarray(jax.jit(precond.cholesky_lower_inverse)(jnp.asarray(w)), np.float64)
    np.testing.assert_allclose(got, want, atol=2e-4 * np.abs(want).max())
    exact = np.linalg.inv(np.linalg.cholesky(w.astype(np.float64)))
    assert np.abs(got - exact).max() <= 2.0 * np.abs(want - exact).max() + 1e-6


def test_fused_cholesky_inverse_nan_where_not_positive_definite_jvp_and_vmap():
    w = _spd(9, 24)
    w[4] = -w[4]  # not positive definite: NaN there only, as LAPACK's factor gives
    f = functools.partial(fused.cholesky_inverse, precond.cholesky_lower_inverse)
    x = np.asarray(jax.jit(f)(jnp.asarray(w)))
    assert np.isnan(x[4]).any() and np.isfinite(np.delete(x, 4, 0)).all()
    w = jnp.asarray(_spd(6, 24, seed=1))
    dw = jnp.asarray(np.random.default_rng(2).normal(size=w.shape), jnp.float32)
    dw = dw + jnp.swapaxes(dw, 1, 2)
    _, got = jax.jit(lambda w, dw: jax.jvp(f, (w,), (dw,)))(w, dw)  # the analytic rule
    _, want = jax.jvp(precond.cholesky_lower_inverse, (w,), (dw,))  # LAPACK's, differentiated
    np.testing.assert_allclose(np.asarray(got), np.asarray(want),
                               atol=1e-4 * float(jnp.abs(want).max()))
    batched = jax.jit(jax.vmap(jax.vmap(f)))
    v = batched(w.reshape(2, 3, 24, 24))
    np.testing.assert_allclose(np.asarray(v).reshape(w.shape), np.asarray(jax.jit(f)(w)),
                               atol=1e-6)
    assert batched.lower(w.reshape(2, 3, 24, 24)).as_text().count(fused.CHOL_TARGET) == 1


def test_smooth_contact_preconditioner_with_the_fused_factor_inverts_the_contact_system():
    """float32, the box of tests/fem/test_smooth_contact.py pressed into a smooth floor: the
    slot correction built on the fused factor inverts ``A0 + D`` as well as the XLA-built
    one does (in float32 both to a few 1e-3: the stiff friction terms), and only the fused
    kernel setting puts the call in the program."""
    m = box_mesh((40.0, 40.0, 20.0), (3, 3, 2))
    bottom = np.flatnonzero(m.nodes[:, 2] < 1e-9)  # 16 nodes
    floor = fem.Floor(height=-5.0, distance=5.0, friction_model="smooth")
    p = fem.Params.create(mass=0.1)
    rng = np.random.default_rng(1)
    b = 9
    x = np.repeat(m.nodes.T[:, :, None], b, 2)
    x[2, bottom[:10]] -= rng.uniform(0.0, 3.0, (10, b))
    v = np.zeros_like(x)
    v[:2, bottom] = rng.normal(0.0, 1.0, (2, 16, b)) * rng.choice([0.1, 10.0, 300.0],
                                                                   (1, 16, b))
    w = jax.random.normal(jax.random.PRNGKey(0), x.shape, jnp.float32)

    def back(kernel):
        body = fem.make_body(m, config=fem.SimConfig(floor=floor, element_kernel=kernel),
                             params=p, contact_slots=16, contact_slot_nodes=bottom,
                             dtype=jnp.float32)

        def f(x, v, w):
            cs = con.smooth_terms(floor, body.contact_mask, x, v, jnp.full((b,), 5.0),
                                  jnp.full((b,), 0.1), 0.01)
            ops = operators.Ops(body, operators.batched_params(p, b, jnp.float32),
                                jnp.broadcast_to(body.rest_x.T[:, :, None], x.shape), None, cs)
            return ops.precond(ops.system(w))

        args = (jnp.asarray(x, jnp.float32), jnp.asarray(v, jnp.float32), w)
        fn = jax.jit(f)
        return np.asarray(fn(*args)), fn.lower(*args).as_text()

    (got, hlo_f), (want, hlo_x) = back("fused"), back("xla")
    for t in (fused.CHOL_TARGET, fused.SOLVE_TARGET):
        assert t in hlo_f and t not in hlo_x
    scale, w = float(jnp.abs(w).max()), np.asarray(w)
    err_fused, err_xla = np.abs(got - w).max() / scale, np.abs(want - w).max() / scale
    assert err_xla < 1e-2 and err_fused <= 1.5 * err_xla


@pytest.mark.parametrize("copies", [3, 70])
def test_fused_point_scatter_equals_the_xla_scatter_with_its_gradient(copies):
    """The cables' points onto the nodes: one block and a tail block of 64 copies."""
    body = leg_scene(dtype=jnp.float32).body
    nodes, w, n = body.cable_nodes, body.cable_w, body.n_nodes
    pf = jnp.asarray(np.random.default_rng(3).normal(size=(3,) + nodes.shape[:2] + (copies,)),
                     jnp.float32)

    def spread(pf, kernel):
        return cab._scatter_points(pf, nodes, w, n, kernel=kernel)

    got, want = (jax.jit(functools.partial(spread, kernel=k))(pf) for k in (True, False))
    assert got.shape == (3, n, copies)
    np.testing.assert_allclose(np.asarray(got), np.asarray(want),
                               atol=1e-6 * float(jnp.abs(want).max()))
    g_k, g_x = (jax.jit(jax.grad(lambda pf, k=k: jnp.sum(jnp.sin(spread(pf, k)))))(pf)
                for k in (True, False))
    np.testing.assert_allclose(np.asarray(g_k), np.asarray(g_x), atol=1e-5)
    batched = jax.jit(jax.vmap(functools.partial(spread, kernel=True), 3, 2))
    two = jnp.stack([pf, 2.0 * pf], 3)  # (3, C, P, 2, B): a vmap over axis 3
    out = batched(two)
    np.testing.assert_allclose(np.asarray(out[:, :, 1]), 2.0 * np.asarray(got), rtol=1e-6,
                               atol=1e-6)
    assert batched.lower(two).as_text().count(fused.SCATTER_TARGET) == 1


@pytest.mark.parametrize("copies, n, m", [(21, 72, 1), (8, 72, 9), (5, 15, 2)])
def test_fused_slot_solve_is_xt_x_c_with_its_gradient_and_vmap(copies, n, m):
    """``Xᵀ X c`` for whole and partial blocks of eight copies, one and several columns,
    against float64, with the XLA einsums' gradient; a vmap is one call of all copies."""
    rng = np.random.default_rng(4)
    x = jnp.asarray(np.tril(rng.normal(size=(copies, n, n))), jnp.float32)
    c = jnp.asarray(rng.normal(size=(n, m, copies)), jnp.float32)
    got = np.asarray(jax.jit(fused.slot_solve)(x, c))
    x64, c64 = np.asarray(x, np.float64), np.asarray(c, np.float64)
    want = np.einsum("blk,lmb->kmb", x64, np.einsum("bkl,lmb->kmb", x64, c64))
    np.testing.assert_allclose(got, want, atol=2e-6 * np.abs(want).max())

    def loss(solve):
        return jax.jit(jax.grad(lambda x, c: jnp.sum(jnp.sin(solve(x, c) / 50.0)), (0, 1)))

    for g, w in zip(loss(fused.slot_solve)(x, c), loss(fused._xla_solve)(x, c), strict=True):
        np.testing.assert_allclose(np.asarray(g), np.asarray(w), atol=1e-5 * float(
            jnp.abs(w).max()))
    if copies % 3 == 0 or copies == 8:
        s = 2 if copies == 8 else 3
        xs = x.reshape((s, copies // s, n, n))
        cs = jnp.moveaxis(c.reshape(n, m, s, copies // s), 2, 0)
        batched = jax.jit(jax.vmap(fused.slot_solve))
        v = np.asarray(batched(xs, cs))
        np.testing.assert_allclose(np.moveaxis(v, 0, 2).reshape(got.shape), got, atol=1e-6 *
                                   np.abs(got).max())
        assert batched.lower(xs, cs).as_text().count(fused.SOLVE_TARGET) == 1


@pytest.mark.parametrize("copies", [3, 600])
def test_fused_column_dot_is_the_sum_over_nodes_with_its_gradient(copies):
    """One block and a tail block of 512 copies."""
    rng = np.random.default_rng(5)
    cols = jnp.asarray(rng.normal(size=(3, 40, 9, copies)), jnp.float32)
    r = jnp.asarray(rng.normal(size=(3, 40, copies)), jnp.float32)
    got = np.asarray(jax.jit(fused.column_dot)(cols, r))
    want = np.einsum("ancb,anb->cb", np.asarray(cols, np.float64), np.asarray(r, np.float64))
    np.testing.assert_allclose(got, want, atol=1e-5 * np.abs(want).max())
    g = jax.jit(jax.grad(lambda c, r: jnp.sum(jnp.sin(fused.column_dot(c, r))), (0, 1)))
    gx = jax.grad(lambda c, r: jnp.sum(jnp.sin(fused._xla_column_dot(c, r))), (0, 1))
    for a, b in zip(g(cols, r), gx(cols, r), strict=True):  # (sin' at round-off apart)
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-4)
