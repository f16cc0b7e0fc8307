"""Element physics against analytic solutions: patch tests, uniaxial stretch, cantilever."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tripod import fem
from tripod.fem import elements as el
from tripod.fem import operators
from tripod.fem import pipeline as pl
from tripod.fem.mesh import box_mesh

E, NU = 15997.6155, 0.0821706941


def _rotation(axis, angle):
    axis = np.asarray(axis, float) / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(angle) * k + (1 - np.cos(angle)) * k @ k


@pytest.fixture(scope="module")
def cube():
    return box_mesh(size=(30.0, 20.0, 25.0), cells=(3, 2, 2))


@pytest.mark.parametrize("material", ["corotational", "neo_hookean"])
@pytest.mark.parametrize("rotation", ["large", "polar"])
def test_rigid_motion_gives_zero_force(cube, material, rotation):
    body = fem.make_body(cube, config=fem.SimConfig(material=material, rotation=rotation))
    p = fem.Params.create(gravity=(0, 0, 0))
    r = _rotation([1.0, 2.0, -0.5], 1.1)
    x = cube.nodes @ r.T + np.array([5.0, -3.0, 7.0])
    f = fem.elastic_forces(body, p, jnp.asarray(x))
    assert float(jnp.abs(f).max()) < 1e-6 * E * 10.0
    # energy invariant under rigid motion (zero)
    assert abs(float(pl.potential_energy(body, p, jnp.asarray(x)))) < 1e-6


@pytest.mark.parametrize("material", ["corotational", "neo_hookean"])
def test_patch_uniform_stress(cube, material):
    """An affine deformation gives identical stress in every element and zero net force on
    interior nodes (rotated by an arbitrary rotation for the corotational element)."""
    body = fem.make_body(cube, config=fem.SimConfig(material=material, rotation="polar"))
    p = fem.Params.create(gravity=(0, 0, 0))
    strain = np.array([[1e-3, 2e-4, 0.0], [2e-4, -5e-4, 1e-4], [0.0, 1e-4, 8e-4]])
    r = _rotation([0.3, -1.0, 0.4], 0.7)
    a = r @ (np.eye(3) + strain)
    x = jnp.asarray(cube.nodes @ a.T)
    f = np.asarray(fem.elastic_forces(body, p, x))
    boundary = np.zeros(cube.n_nodes, bool)
    for k in ("x0", "x1", "y0", "y1", "z0", "z1"):
        boundary[cube.node_set(k)] = True
    assert (~boundary).sum() > 0
    scale = np.abs(f[boundary]).max()
    assert np.abs(f[~boundary]).max() < 1e-9 * scale
    # identical element stresses: element gradients of the field are all equal
    xi = operators.to_internal(x[None])
    F = el.grad_field(el.gather_elements(xi, body.tets), body.grad_n)[..., 0]
    np.testing.assert_allclose(np.asarray(F), np.broadcast_to(a[:, :, None], F.shape),
                               atol=1e-12)
    # total force on the body is zero (equilibrium of internal forces)
    assert np.abs(f.sum(0)).max() < 1e-9 * scale


def test_corotational_force_matches_autodiff_oracle(cube):
    """Hand-written kernel == −∇ of ½(Qᵀx−X)ᵀK0(Qᵀx−X) with Q held fixed; tangent == its jvp."""
    body = fem.make_body(cube, config=fem.SimConfig(tangent="element"))
    p = fem.Params.create(gravity=(0, 0, 0))
    rng = np.random.default_rng(0)
    x = jnp.asarray(cube.nodes + rng.normal(scale=0.3, size=cube.nodes.shape))
    lam, mu = el.lame(p.E, p.nu)
    xi = operators.to_internal(x[None])
    pb = operators.batched_params(p, 1, x.dtype)
    ops = operators.Ops(body, pb, xi)
    Q = ops.Q[..., 0]  # (3, 3, E)

    # Per-element energy via element stiffness built from shape gradients (independent path).
    gn, vol = np.asarray(body.grad_n), np.asarray(body.vol)
    bmat = np.zeros((len(gn), 6, 12))
    for i in range(4):
        g = gn[:, i]
        c = 3 * i
        bmat[:, 0, c], bmat[:, 1, c + 1], bmat[:, 2, c + 2] = g[:, 0], g[:, 1], g[:, 2]
        bmat[:, 3, c], bmat[:, 3, c + 1] = g[:, 1], g[:, 0]
        bmat[:, 4, c + 1], bmat[:, 4, c + 2] = g[:, 2], g[:, 1]
        bmat[:, 5, c], bmat[:, 5, c + 2] = g[:, 2], g[:, 0]
    lam_f, mu_f = float(lam), float(mu)
    d = np.zeros((6, 6))
    d[:3, :3] = lam_f
    d[np.arange(3), np.arange(3)] += 2 * mu_f
    d[3:, 3:] = np.eye(3) * mu_f
    ke = np.einsum("e,eki,kl,elj->eij", vol, bmat, d, bmat)

    def energy2(xx):
        q = jax.lax.stop_gradient(Q)
        loc = jnp.einsum("cae,eic->eia", q, xx[body.tets]) - cube.nodes[body.tets]
        u = loc.reshape(-1, 12)
        return 0.5 * jnp.einsum("ei,eij,ej->", u, ke, u)

    f_oracle = -jax.grad(energy2)(x)
    f_kernel = fem.elastic_forces(body, p, x)
    np.testing.assert_allclose(np.asarray(f_kernel), np.asarray(f_oracle),
                               atol=1e-9 * float(jnp.abs(f_oracle).max()))
    v = jnp.asarray(rng.normal(size=x.shape))
    hv = jax.jvp(jax.grad(energy2), (x,), (v,))[1]
    tv = operators.from_internal(ops.tangent(operators.to_internal(v[None])))[0]
    np.testing.assert_allclose(np.asarray(tv), np.asarray(hv), atol=1e-9 * float(
        jnp.abs(hv).max()))
    # and the energy used by potential_energy agrees with the oracle
    np.testing.assert_allclose(float(pl.potential_energy(body, p.replace(
        gravity=jnp.zeros(3)), x)), float(energy2(x)), rtol=1e-10)


@pytest.mark.compile_bound
def test_warped_tangent_equals_element_tangent_when_the_body_turns_rigidly(cube):
    """The warped tangent R K0 Rᵀ (one shared sparse rest stiffness, rotated per node) equals
    the element tangent Σ Q K0ₑ Qᵀ when every element and node turns by the same R (and at
    rest), for every copy of batches of 1, 3, 8, 12 and 16 copies: the sparse product pads its
    columns to a multiple of 8, and from 16 copies on the kernels use plane lists."""
    warped = fem.make_body(cube, config=fem.SimConfig(tangent="warped"))
    element = fem.make_body(cube, config=fem.SimConfig(tangent="element"))
    rng = np.random.default_rng(3)
    for r in (np.eye(3), _rotation([1.0, -2.0, 0.5], 1.1)):
        x = cube.nodes @ r.T + np.array([5.0, -3.0, 2.0])
        for b in (1, 3, 8, 12, 16):
            p = fem.Params.create(E=jnp.asarray(rng.uniform(0.5, 2.0, b) * E), nu=NU)
            pb = operators.batched_params(p, b, jnp.float64)
            xi = operators.to_internal(jnp.broadcast_to(jnp.asarray(x), (b,) + x.shape))
            v = jnp.asarray(rng.normal(size=(3, cube.nodes.shape[0], b)))
            tw = operators.Ops(warped, pb, xi).tangent(v)
            te = operators.Ops(element, pb, xi).tangent(v)
            assert tw.shape == te.shape == v.shape
            np.testing.assert_allclose(np.asarray(tw), np.asarray(te),
                                       atol=1e-10 * float(jnp.abs(te).max()))


def _static(body, params, x0, steps=40, jit=jax.jit):
    """Quasi-static solve: a large implicit step with Newton iterations, repeated."""
    s = fem.init_state(body, x=x0)
    u = jnp.zeros((max(body.n_cables, 0),))
    run = jit(lambda s: fem.rollout(body, params, s, jnp.zeros((steps,) + u.shape))[0])
    return run(s)


@pytest.mark.compile_bound
@pytest.mark.parametrize("material", ["corotational", "neo_hookean"])
def test_uniaxial_stretch_recovers_E_and_nu(material):
    lx, w = 100.0, 20.0
    mesh = box_mesh(size=(lx, w, w), cells=(5, 2, 2))
    origin = mesh.nodes_in_box([-1e-6] * 3, [1e-6] * 3)
    y_edge = mesh.nodes_in_box([-1e-6, w - 1e-6, -1e-6], [1e-6, w + 1e-6, 1e-6])
    z_edge = mesh.nodes_in_box([-1e-6, -1e-6, w - 1e-6], [1e-6, 1e-6, w + 1e-6])
    cfg = fem.SimConfig(dt=1.0, newton_iters=3, cg_iters=60, material=material)
    body = fem.make_body(mesh, fixed_axes=[("x0", "x"), ("x1", "x"), (origin, "yz"),
                                           (y_edge, "z"), (z_edge, "y")], config=cfg)
    p = fem.Params.create(gravity=(0, 0, 0))
    strain = 1e-3
    x0 = mesh.nodes.copy()
    x0[mesh.node_set("x1"), 0] += strain * lx
    s = _static(body, p, jnp.asarray(x0), steps=6)
    f = np.asarray(fem.elastic_forces(body, p, s.x))
    reaction = -f[mesh.node_set("x1"), 0].sum()  # force the clamp must apply
    e_fit = reaction / (w * w) / strain
    x = np.asarray(s.x)
    lateral = (x[mesh.node_set("y1"), 1].mean() - x[mesh.node_set("y0"), 1].mean() - w) / w
    nu_fit = -lateral / strain
    assert abs(e_fit / E - 1) < 0.01, e_fit
    assert abs(nu_fit / NU - 1) < 0.01, nu_fit


def test_cantilever_under_gravity_matches_euler_bernoulli(jit_running):
    """Clamped bar under its own weight: tip deflection q L⁴ / (8 E I) within 10%.

    Linear tetrahedra lock in bending; with this Kuhn-split box the ratio to Euler–Bernoulli is
    0.83 at 4×4 cells through the section, 0.88 at 6×6 and 0.93 at 8×8 (19,200 tets, used here).
    """
    length, h = 200.0, 20.0
    mesh = box_mesh(size=(length, h, h), cells=(50, 8, 8))
    cfg = fem.SimConfig(dt=1.0, cg_iters=1500, mass_mode="lumped",
                        preconditioner="block_jacobi")
    mass = 0.08  # kg
    body = fem.make_body(mesh, fixed="x0", config=cfg)
    p = fem.Params.create(mass=mass)
    s = _static(body, p, jnp.asarray(mesh.nodes), steps=3, jit=jit_running)
    tip = np.asarray(s.x)[mesh.node_set("x1"), 2].mean() - h / 2
    q = mass * 9810.0 / length
    inertia = h**4 / 12
    expected = -q * length**4 / (8 * E * inertia)
    assert abs(tip / expected - 1) < 0.10, (tip, expected)
