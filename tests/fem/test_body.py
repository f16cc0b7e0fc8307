"""make_body: the constant data of a body, checked against what it must be."""

import jax.numpy as jnp
import numpy as np
import pytest

from tripod import fem
from tripod.fem import operators
from tripod.fem.mesh import box_mesh, load_mesh, tet_volumes

BOX = box_mesh(size=(60.0, 20.0, 20.0), cells=(3, 1, 1))


def test_masses_volumes_and_fixed_dofs():
    body = fem.make_body(BOX, fixed="x0", fixed_axes=[("x1", "z")],
                         config=fem.SimConfig(mass_mode="lumped"))
    w = np.asarray(body.mass_w)
    assert w.sum() == pytest.approx(1.0) and np.all(w > 0)
    vol = np.asarray(body.vol)
    np.testing.assert_allclose(vol, tet_volumes(BOX.nodes, BOX.tets))
    assert vol.sum() == pytest.approx(60.0 * 20.0 * 20.0)
    free = np.asarray(body.free)
    assert np.all(free[:, BOX.node_set("x0")] == 0)
    x1 = np.setdiff1d(BOX.node_set("x1"), BOX.node_set("x0"))
    assert np.all(free[2, x1] == 0) and np.all(free[:2, x1] == 1)
    assert body.has_fixed
    uniform = fem.make_body(BOX, config=fem.SimConfig(mass_mode="uniform"))
    np.testing.assert_allclose(np.asarray(uniform.mass_w), 1.0 / BOX.n_nodes)


@pytest.mark.parametrize("kind", ["dense", "block_jacobi", "two_level"])
def test_preconditioner_inverts_the_nominal_rest_matrix(kind):
    """Dense: P A0 = I exactly at the nominal parameters. Block-Jacobi: P inverts A0's 3×3
    node blocks (P A0 has identity diagonal blocks). Two-level: P is symmetric positive
    definite and exact on the coarse space (P A0 u = u for its modes u), which holds A0's
    lowest eigenvectors."""
    params = fem.Params.create(E=5000.0, nu=0.3, mass=0.1)
    body = fem.make_body(BOX, fixed="x0", params=params, dtype=jnp.float64,
                         config=fem.SimConfig(preconditioner=kind, tangent="warped",
                                              coarse_modes=8))
    n = body.n_nodes
    pb = operators.batched_params(params, 3 * n, jnp.float64)
    x = jnp.broadcast_to(body.rest_x.T[:, :, None], (3, n, 3 * n))
    ops = operators.Ops(body, pb, x)
    eye = jnp.eye(3 * n).reshape(3, n, 3 * n)  # column j = unit vector of dof j (component-major)
    a0 = np.asarray(ops.system(eye)).reshape(3 * n, 3 * n)  # A0 e_j
    pa = np.asarray(ops.precond(jnp.asarray(a0.reshape(3, n, 3 * n)))).reshape(3 * n, 3 * n)
    free = np.asarray(body.free).reshape(-1) > 0
    if kind == "dense":
        np.testing.assert_allclose(pa[np.ix_(free, free)], np.eye(free.sum()), atol=1e-9)
    elif kind == "two_level":
        u = np.asarray(body.precond_coarse)
        assert u.shape == (3 * n, 8) and np.all(u[~free] == 0)
        np.testing.assert_allclose(u.T @ u, np.eye(8), atol=1e-9)
        # the lowest 8 eigenvalues of A0 on the free dofs, and their eigenvectors
        lam = np.linalg.eigvalsh(a0[np.ix_(free, free)])
        np.testing.assert_allclose(1.0 / np.asarray(body.precond_coarse_inv), lam[:8],
                                   rtol=1e-9)
        np.testing.assert_allclose(a0 @ u, u * lam[:8], atol=1e-9 * lam[-1])
        np.testing.assert_allclose(pa @ u, u, atol=1e-9)  # exact on span(U)
        pm = np.asarray(ops.precond(jnp.asarray(np.eye(3 * n).reshape(3, n, 3 * n)))).reshape(
            3 * n, 3 * n)[np.ix_(free, free)]
        np.testing.assert_allclose(pm, pm.T, atol=1e-12 * np.abs(pm).max())
        assert np.linalg.eigvalsh(pm).min() > 0
        # and not exact elsewhere: the complement gets only node blocks
        assert np.abs(pa[np.ix_(free, free)] - np.eye(free.sum())).max() > 1e-2
    else:
        blocks = pa.reshape(3, n, 3, n)[:, np.arange(n), :, np.arange(n)]  # (n, 3, 3)
        ok = free.reshape(3, n).all(0)
        np.testing.assert_allclose(blocks[ok], np.broadcast_to(np.eye(3), blocks[ok].shape),
                                   atol=1e-9)


@pytest.mark.parametrize("mesh", ["beam", "tripod_coarse"])
def test_the_compressed_preconditioner_is_close_to_the_exact_inverse_and_applies_as_its_dense_form(
        mesh):
    """``SimConfig.precond_compression``: the node-cluster factors apply as the dense matrix
    the body keeps (which the slots and cable columns use), and that matrix's spectrum against
    the exact inverse of A0 lies within 1 ± 0.02; its product costs at most half the dense
    one. On a clamped beam cut into segments the coupling of two segments passes through a
    cross-section of 3 × 3 nodes, so the inverse's off-diagonal blocks have rank ≤ 27 per
    interface and the compression is exact; the robot's clusters touch along wider surfaces
    and its compression is not."""
    m, fixed = ((box_mesh(size=(240.0, 20.0, 20.0), cells=(24, 2, 2)), "x0") if mesh == "beam"
                else (load_mesh(mesh), None))
    body = fem.make_body(m, fixed=fixed, dtype=jnp.float64)
    cp = body.precond_blocks
    assert cp.active and len(cp.blocks) >= 2
    n = body.n_nodes
    sizes = [u.shape for u in cp.bases]
    cost = (sum(a * a for a, _ in sizes) + 2 * sum(a * k for a, k in sizes)
            + sum(k for _, k in sizes) ** 2)
    assert cost <= 0.5 * (3 * n) ** 2
    pb = operators.batched_params(fem.Params.create(), 3 * n, jnp.float64)
    ops = operators.Ops(body, pb, jnp.broadcast_to(body.rest_x.T[:, :, None], (3, n, 3 * n)))
    eye = jnp.eye(3 * n).reshape(3, n, 3 * n)
    free = np.asarray(body.free).reshape(-1) > 0
    applied = np.asarray(ops.precond(eye)).reshape(3 * n, 3 * n)[np.ix_(free, free)]
    dense = np.asarray(body.precond)[np.ix_(free, free)]
    np.testing.assert_allclose(applied, dense, atol=1e-12 * np.abs(dense).max())
    a0 = np.asarray(ops.system(eye)).reshape(3 * n, 3 * n)[np.ix_(free, free)]
    chol = np.linalg.cholesky(a0)  # eig(P A0) = eig(Lᵀ P L)
    eig = np.linalg.eigvalsh(chol.T @ dense @ chol)
    assert 0.98 <= eig.min() and eig.max() <= 1.02
    if mesh == "beam":
        assert max(k for _, k in sizes) <= 2 * 27
        np.testing.assert_allclose(eig, 1.0, atol=1e-8)
    else:
        assert eig.max() - eig.min() > 1e-6  # compressed, not the exact inverse
    exact = fem.make_body(m, fixed=fixed, dtype=jnp.float64,
                          config=fem.SimConfig(precond_compression=None))
    assert not exact.precond_blocks.active
    np.testing.assert_allclose(np.asarray(exact.precond)[np.ix_(free, free)] @ a0,
                               np.eye(free.sum()), atol=1e-8)


def test_bad_specifications_raise():
    with pytest.raises(KeyError, match="unknown cable"):
        fem.make_body(BOX, cables=["nope"])
    with pytest.raises(ValueError, match="axes"):
        fem.make_body(BOX, fixed_axes=[("x0", "w")])
    with pytest.raises(ValueError, match="contact_slots"):
        fem.make_body(BOX, contact_slots=-1)
    with pytest.raises(ValueError, match="precond_compression"):
        fem.SimConfig(precond_compression=2.0)
    with pytest.raises((KeyError, ValueError)):
        fem.make_body(BOX, fixed="no_such_set")
