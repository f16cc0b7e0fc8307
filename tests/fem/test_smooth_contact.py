"""The one-solve smooth floor contact (``Floor.friction_model = "smooth"``): penalty normal
force, regularised Coulomb friction with a lagged normal force, checked against closed-form
mechanics (a block on a slope, a dropped block), conservation (momentum balance at rest,
no energy gain), the robot standing and on a slope, the preconditioner's exactness, and
gradients against central differences in float64."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tripod import fem
from tripod.fem import contact as con
from tripod.fem import operators
from tripod.fem.mesh import box_mesh

G = 9810.0
MASS = 0.1  # kg, the block


def _block(theta_deg=0.0, mu=0.5, drop=0.0, cg=4, cells=(2, 2, 2)):
    """A 40×40×20 mm, 0.1 kg block ``drop`` mm above the contact surface of a floor tilted
    by theta about y (floor plane at the origin, 5 mm contact distance). Returns (body,
    params, floor normal, down-slope unit vector)."""
    th = np.deg2rad(theta_deg)
    rot = np.array([[np.cos(th), 0, -np.sin(th)], [0, 1, 0], [np.sin(th), 0, np.cos(th)]])
    n = rot @ [0.0, 0.0, 1.0]
    m = box_mesh((40.0, 40.0, 20.0), cells, origin=(-20.0, -20.0, 0.0))
    m = m.transformed(rotation=rot, translation=n * (5.0 + drop))
    floor = fem.Floor(height=0.0, normal=tuple(n), distance=5.0, friction_model="smooth")
    p = fem.Params.create(mass=MASS, friction=mu)
    b = fem.make_body(m, config=fem.SimConfig(floor=floor, cg_iters=cg), params=p,
                      contact_slots=16)
    g = np.array([0.0, 0.0, -G])
    gt = g - n * (g @ n)
    down = gt / np.linalg.norm(gt) if theta_deg else np.array([1.0, 0.0, 0.0])
    return b, p, n, down


@pytest.fixture(scope="module")
def rollout_fn():
    return jax.jit(fem.rollout, static_argnames=("batched", "remat", "save_every"))


def _slide(b, p, down, rollout_fn, steps):
    _, traj = rollout_fn(b, p, fem.init_state(b), jnp.zeros((steps, 0)))
    com = np.asarray(traj.x).mean(1)
    return traj, (com - com[0]) @ down


@pytest.mark.compile_bound
def test_block_slides_down_a_slope_at_g_sin_minus_mu_cos(rollout_fn):
    theta, mu = 30.0, 0.3
    b, p, n, down = _block(theta, mu, drop=2.0)
    traj, s = _slide(b, p, down, rollout_fn, 200)
    t = np.arange(1, 201) * 0.01
    accel = 2 * np.polyfit(t[80:], s[80:], 2)[0]  # after landing
    th = np.deg2rad(theta)
    assert accel == pytest.approx(G * (np.sin(th) - mu * np.cos(th)), rel=0.03)
    f = np.asarray(traj.contact[-1]).sum(0)
    assert f @ n == pytest.approx(MASS * G * np.cos(th), rel=0.01)  # the normal load
    assert -(f @ down) == pytest.approx(mu * MASS * G * np.cos(th), rel=0.03)  # μ times it


@pytest.mark.compile_bound
@pytest.mark.parametrize("theta,mu", [(20.0, 0.5), (25.0, 5.0)])
def test_block_on_a_slope_inside_the_cone_creeps_at_the_regularised_rate(theta, mu,
                                                                        rollout_fn):
    """Inside the friction cone the regularised law ``μ fₙ v/√(v² + ε²) = m g sin θ`` gives a
    steady creep ``v = ε r / √(1 − r²)``, r = tan θ / μ (the study's μ = 5 on 25°: 0.19 mm/s,
    under 1 mm in 2 s)."""
    b, p, n, down = _block(theta, mu, drop=0.0)
    _, s = _slide(b, p, down, rollout_fn, 300)
    speed = (s[-1] - s[100]) / 2.0  # mm/s over the last 2 s
    r = np.tan(np.deg2rad(theta)) / mu
    eps = b.config.floor.slip_speed
    assert speed == pytest.approx(eps * r / np.sqrt(1 - r * r), rel=0.05)
    if mu == 5.0:
        assert s[-1] - s[100] < 1.0


def _energy(b, p, x, v):
    """Kinetic + gravitational + elastic + penalty energy (µJ) of one state."""
    fl = b.config.floor
    depth = jnp.maximum(-fl.gap(x), 0.0) * b.contact_mask
    d1, k = fl.stiff_depth, fl.stiffness
    pen = jnp.where(depth > d1, k * (d1**3 / 3 + d1**2 * (depth - d1) + d1 * (depth - d1)**2),
                    k * depth**3 / 3)
    return (fem.kinetic_energy(b, p, v) + fem.potential_energy(b, p, x) + jnp.sum(pen))


@pytest.mark.compile_bound
def test_dropped_block_gains_no_energy_and_never_reaches_the_floor_plane(rollout_fn):
    b, p, n, _ = _block(0.0, 0.5, drop=50.0)
    _, traj = rollout_fn(b, p, fem.init_state(b), jnp.zeros((100, 0)))
    x, v = np.asarray(traj.x), np.asarray(traj.v)
    # the floor plane is 5 mm below the contact surface: the block lands ~1 mm into the
    # penalty zone at 990 mm/s and never gets near the plane
    assert (x[..., 2]).min() > 2.5
    e0 = float(_energy(b, p, fem.init_state(b).x, fem.init_state(b).v))
    e = np.asarray(jax.vmap(lambda xx, vv: _energy(b, p, xx, vv))(traj.x, traj.v))
    scale = MASS * G * 50.0  # the drop's energy
    assert e.max() <= e0 + 1e-3 * scale  # implicit Euler only dissipates
    # step to step, the linearised penalty exchanges energy with the elastic ringing
    # inexactly: +0.2 % of the drop's energy once, just after the impact
    assert np.all(np.diff(e) <= 5e-3 * scale)
    assert e[-1] < e0 - 0.9 * scale  # the impact is inelastic
    assert np.abs(v[-1]).max() < 1.0  # and it comes to rest


@pytest.mark.compile_bound
def test_momentum_balance_at_rest(rollout_fn):
    """Resting on the floor, the contact impulse over 1 s equals weight × time."""
    b, p, _, _ = _block(0.0, 0.5, drop=0.0)
    s, _ = rollout_fn(b, p, fem.init_state(b), jnp.zeros((100, 0)), save_every=100)  # settle
    _, traj = rollout_fn(b, p, s, jnp.zeros((100, 0)))
    impulse = np.asarray(traj.contact).sum(axis=(0, 1)) * 0.01
    assert impulse == pytest.approx([0.0, 0.0, MASS * G * 1.0], abs=0.01 * MASS * G)
    mom = MASS * np.asarray(traj.v[-1]).mean(0) - MASS * np.asarray(s.v).mean(0)
    np.testing.assert_allclose(mom, 0.0, atol=1e-3 * MASS * G)


@pytest.mark.compile_bound
def test_step_is_continuous_as_the_last_contact_leaves_the_floor():
    """Off the floor the step removes the unconverged CG residual's net force and torque by
    a rigid correction (``solver.rigid_balance``); on it the contacts take the balance. The
    hand-over is continuous: a spinning, deformed block (one CG iteration, so the residual
    is large) whose lowest node sits δ above or below the contact surface steps to states
    that differ by O(δ). An on/off gate there made the robot's walk jump (0.041 mm in 200
    steps of a gait, ``experiments/walk_jump.py``)."""
    b, p, n, _ = _block(0.0, 0.5, drop=0.0, cg=1)
    s0 = fem.init_state(b)
    rng = np.random.default_rng(0)
    x = np.asarray(s0.x) + rng.normal(0.0, 0.5, s0.x.shape)
    x[:, 2] += 5.0 - x[:, 2].min()  # the lowest node at the contact surface
    spin = np.cross([0.0, 0.0, 3.0], x - x.mean(0))  # rad/s about the normal: vₙ = 0
    step = jax.jit(fem.step)
    u = jnp.zeros(0)

    def at(dz):
        s = s0.replace(x=jnp.asarray(x + dz * np.asarray(n)), v=jnp.asarray(spin))
        out = step(b, p, s, u)
        return np.asarray(out.x), np.asarray(out.contact)

    off, c_off = at(1e-6)
    on, c_on = at(-1e-6)
    assert np.abs(c_off).max() == 0.0 and np.abs(c_on).max() > 0.0  # it straddles the edge
    far, _ = at(0.5)  # off the floor the correction is on, and large
    bal = fem.step(b.replace(config=b.config.replace(rigid_balance=False)), p,
                   s0.replace(x=jnp.asarray(x + 0.5 * np.asarray(n)), v=jnp.asarray(spin)), u)
    assert np.abs(far - np.asarray(bal.x)).max() > 1.0
    # across the edge the states differ by O(δ): 2.6e-4 mm at δ = 1e-6 mm, 100× less than at
    # δ = 1e-4 mm (the gate made them differ by the correction)
    near = np.abs(on - off).max()
    assert near < 1e-3
    wide = np.abs(at(-1e-4)[0] - at(1e-4)[0]).max()
    assert near == pytest.approx(0.01 * wide, rel=0.05)


@pytest.mark.compile_bound
def test_sliding_block_decelerates_at_mu_g_and_never_reverses(rollout_fn):
    mu = 0.5
    b, p, _, _ = _block(0.0, mu, drop=0.0)
    s, _ = rollout_fn(b, p, fem.init_state(b), jnp.zeros((50, 0)), save_every=50)  # settle
    s = s.replace(v=s.v.at[:, 0].add(300.0))
    _, traj = rollout_fn(b, p, s, jnp.zeros((30, 0)))
    vel = np.concatenate([[300.0], np.asarray(traj.v).mean(1)[:, 0]])
    fast = np.flatnonzero(vel > 2 * mu * G * 0.01)  # more than two steps from stopping
    assert len(fast) >= 4
    decel = -np.polyfit(fast * 0.01, vel[fast], 1)[0]
    assert decel == pytest.approx(mu * G, rel=0.03)
    # it stops within a few steps of Coulomb's stopping time and is never thrown back
    stop = np.argmax(np.abs(vel) < 1.0) * 0.01
    assert stop == pytest.approx(300.0 / (mu * G), abs=0.03)
    assert vel.min() > -1.0
    assert abs(vel[-1]) < 1.0


@pytest.mark.compile_bound
def test_smooth_slot_correction_is_the_exact_inverse_with_the_contact_stiffness():
    """At rest (R = I) the preconditioner with the Woodbury slot correction inverts
    ``A0 + D`` exactly when every contact node sits in a slot (any loads and slips, nodes
    out of contact included); without the correction it does not."""

    m = box_mesh((40.0, 40.0, 20.0), (3, 3, 2))
    bottom = np.flatnonzero(m.nodes[:, 2] < 1e-9)  # 16 nodes
    floor = fem.Floor(height=-5.0, distance=5.0, friction_model="smooth")
    p = fem.Params.create(mass=0.1)
    body = fem.make_body(m, config=fem.SimConfig(floor=floor), params=p, contact_slots=16,
                         contact_slot_nodes=bottom)
    n, b = body.n_nodes, 2
    rng = np.random.default_rng(1)
    x = np.repeat(np.asarray(body.rest_x).T[:, :, None], b, 2)
    v = np.zeros((3, n, b))
    x[2, bottom[:10], 0] -= rng.uniform(0.0, 3.0, 10)  # copy 0: 10 nodes pressed in
    x[2, bottom[4:15], 1] -= rng.uniform(0.0, 3.0, 11)  # copy 1: 11
    v[:2, bottom] = rng.normal(0.0, 1.0, (2, 16, b)) * rng.choice([0.1, 10.0, 300.0],
                                                                   (1, 16, b))
    cs = con.smooth_terms(floor, body.contact_mask, jnp.asarray(x), jnp.asarray(v),
                          jnp.asarray([5.0, 0.5]), jnp.asarray([0.1, 0.1]), 0.01)
    assert float(cs.act.sum()) == 21 and float(jnp.abs(cs.kb).max()) > 0
    xr = jnp.broadcast_to(body.rest_x.T[:, :, None], (3, n, b))
    ops = operators.Ops(body, operators.batched_params(p, b, jnp.float64), xr, None, cs)
    w = jax.random.normal(jax.random.PRNGKey(0), (3, n, b), jnp.float64)
    back = ops.precond(ops.system(w))
    np.testing.assert_allclose(np.asarray(back), np.asarray(w), atol=1e-9 * float(
        jnp.abs(w).max()))
    plain = dataclasses.replace(body, contact_slots=0)
    ops0 = operators.Ops(plain, operators.batched_params(p, b, jnp.float64), xr, None, cs)
    assert float(jnp.abs(ops0.precond(ops0.system(w)) - w).max()) > 1e-2 * float(
        jnp.abs(w).max())


def _pressed_box(b, presses):
    """b copies of a 40×40×20 mm box (3×3×2 cells) standing on the contact surface of a
    smooth floor, internal layout: for each ``(bottom-node slice, copy)`` of ``presses`` those
    bottom nodes pressed 0.5–3 mm into the contact band, and every bottom node sliding at
    random speeds of 0.1, 10 or 300 mm/s. → ``(mesh, bottom (16,), floor, params, x, v)``."""
    m = box_mesh((40.0, 40.0, 20.0), (3, 3, 2))
    bottom = np.flatnonzero(m.nodes[:, 2] < 1e-9)  # 16 nodes
    floor = fem.Floor(height=-5.0, distance=5.0, friction_model="smooth")
    rng = np.random.default_rng(2)
    x = np.repeat(m.nodes.T[:, :, None], b, 2)
    v = np.zeros((3, m.n_nodes, b))
    for nodes, copy in presses:
        x[2, bottom[nodes], copy] -= rng.uniform(0.5, 3.0, len(bottom[nodes]))
    v[:2, bottom] = rng.normal(0.0, 1.0, (2, 16, b)) * rng.choice([0.1, 10.0, 300.0],
                                                                   (1, 16, b))
    return m, bottom, floor, fem.Params.create(mass=0.1), x, v


@pytest.mark.compile_bound
def test_roaming_slots_make_the_preconditioner_exact_off_the_static_slot_set():
    """Contacts off the static slot set (a robot on its platform: the feet are the static
    set) get exact roaming slots, the K stiffest per copy: with K ≥ the contacts off the set
    the corrected preconditioner inverts ``A0 + D`` at rest; with fewer it does not. Many
    columns at once (the cables' P Jᵀ) equal the columns one by one."""

    b = 2  # copy 0: 3 contacts off the set (the first 8 bottom nodes), copy 1: 7
    m, bottom, floor, p, x, v = _pressed_box(b, [(slice(0, 11), 0), (slice(4, 15), 1)])
    n = m.n_nodes
    xr = jnp.broadcast_to(jnp.asarray(m.nodes.T)[:, :, None], (3, n, b))
    w = jax.random.normal(jax.random.PRNGKey(0), (3, n, b), jnp.float64)
    scale = float(jnp.abs(w).max())

    def ops_with(roaming):
        body = fem.make_body(m, config=fem.SimConfig(floor=floor), params=p, contact_slots=8,
                             contact_slot_nodes=bottom[:8], contact_roaming_slots=roaming)
        cs = con.smooth_terms(floor, body.contact_mask, jnp.asarray(x), jnp.asarray(v),
                              jnp.asarray([5.0, 0.5]), jnp.asarray([0.1, 0.1]), 0.01)
        assert float(cs.act.sum()) == 22
        return body, operators.Ops(body, operators.batched_params(p, b, jnp.float64), xr,
                                   None, cs)

    body, ops = ops_with(8)
    roam = set(np.asarray(body.roam_nodes).tolist())
    assert body.contact_roaming_slots == 8 and not roam & set(bottom[:8].tolist())
    assert set(bottom[8:].tolist()) <= roam
    np.testing.assert_allclose(np.asarray(ops.precond(ops.system(w))), np.asarray(w),
                               atol=1e-9 * scale)
    cols = jax.random.normal(jax.random.PRNGKey(1), (3, n, 4, b), jnp.float64)
    one_by_one = jnp.stack([ops.precond(cols[:, :, j]) for j in range(4)], 2)
    np.testing.assert_allclose(np.asarray(ops.precond(cols)), np.asarray(one_by_one),
                               atol=1e-12 * float(jnp.abs(one_by_one).max()))
    with pytest.raises(ValueError, match="contact_roaming_slots must be >= 0"):
        fem.make_body(m, config=fem.SimConfig(floor=floor), params=p, contact_slots=8,
                      contact_roaming_slots=-1)
    with pytest.raises(ValueError, match="needs contact_slots"):
        fem.make_body(m, config=fem.SimConfig(floor=floor), params=p, contact_roaming_slots=4)
    for roaming in (0, 4):  # copy 1 has 7 contacts off the set
        _, ops_few = ops_with(roaming)
        err = jnp.abs(ops_few.precond(ops_few.system(w)) - w).max(axis=(0, 1))
        assert float(err[1]) > 1e-3 * scale
        if roaming == 4:  # copy 0's 3 fit
            assert float(err[0]) < 1e-9 * scale


@pytest.mark.compile_bound
def test_roaming_slots_for_a_share_of_the_copies_keep_the_preconditioner_exact():
    """Roaming slots built for the C copies touching off the static set only (the others
    get the static slots alone): the corrected preconditioner still inverts ``A0 + D`` on
    every copy, also on many columns at once; with C below the copies that touch off the set
    the one left out is not exact. In a step (64 copies: the subset's batch size), a batch
    with no copy touching off the set takes the static slots alone, one with more copies
    touching off it than C takes the subset of 4C, and one with more than 4C falls back to
    roaming slots for all: all four step like the share of 1 to round-off."""
    from tripod.fem import precond

    b = 4  # copy 0: 3 contacts off the set, copy 1: on the set only, copy 2: none, copy 3: 7
    m, bottom, floor, p, x, v = _pressed_box(
        b, [(slice(0, 11), 0), (slice(0, 8), 1), (slice(4, 15), 3)])
    n = m.n_nodes
    xr = jnp.broadcast_to(jnp.asarray(m.nodes.T)[:, :, None], (3, n, b))
    w = jax.random.normal(jax.random.PRNGKey(0), (3, n, b), jnp.float64)
    cols = jax.random.normal(jax.random.PRNGKey(1), (3, n, 4, b), jnp.float64)
    scale = float(jnp.abs(w).max())
    cfg = fem.SimConfig(floor=floor)
    body = fem.make_body(m, config=cfg, params=p, contact_slots=8, contact_slot_nodes=bottom[:8],
                         contact_roaming_slots=8, contact_roaming_share=0.5)
    cs = con.smooth_terms(floor, body.contact_mask, jnp.asarray(x), jnp.asarray(v),
                          jnp.full(b, 5.0), jnp.full(b, 0.1), 0.01)
    assert np.asarray(jnp.sum(precond.roaming_score(body, cs) > 0, 0)).tolist() == [3, 0, 0, 7]
    assert precond.roaming_copies(body, b) is None  # below the subset's batch size
    assert precond.roaming_copies(body, 64) == 32
    def subset_precond(copies, w, cols):  # jitted: eagerly, the ops ran one by one (20 s)
        ops = operators.Ops(body, operators.batched_params(p, b, jnp.float64), xr, None, cs)
        ops.slots = precond.RoamingSubset(body, cs, ops.R, copies)
        one_by_one = jnp.stack([ops.precond(cols[:, :, j]) for j in range(4)], 2)
        return ops.precond(ops.system(w)), ops.precond(cols), one_by_one, ops.slots.sub

    for copies in (2, 1):
        back, many, one_by_one, sub = jax.jit(subset_precond, static_argnums=0)(copies, w, cols)
        err = jnp.abs(back - w).max(axis=(0, 1))
        if copies == 2:
            assert sorted(np.asarray(sub).tolist()) == [0, 3]
            assert float(err.max()) < 1e-9 * scale
            np.testing.assert_allclose(np.asarray(many), np.asarray(one_by_one),
                                       atol=1e-12 * float(jnp.abs(one_by_one).max()))
        else:  # copy 3 has the most: copy 0 is left with the static slots
            assert float(err[0]) > 1e-3 * scale and float(err[1:].max()) < 1e-9 * scale
    with pytest.raises(ValueError, match="contact_roaming_share must be in"):
        fem.make_body(m, config=cfg, params=p, contact_slots=8, contact_roaming_share=0.0)
    with pytest.raises(ValueError, match="needs the smooth contact"):
        fem.make_body(m, config=fem.SimConfig(), params=p, contact_slots=8,
                      contact_roaming_share=0.5)

    # the step: 64 copies, C = 8 (then 32); 0, 2, 16 and 40 of them touching off the set
    body = body.replace(contact_roaming_share=1 / 8)
    assert precond.roaming_shares(body, 64) == (1 / 8, 1 / 2)
    assert precond.roaming_shares(body, 32) == ()
    step = jax.jit(fem.step_batch)
    for touching in (0, 2, 16, 40):
        xs = np.repeat(m.nodes[None], 64, 0)  # the bottom on the contact surface
        xs[:touching, bottom[8:], 2] -= 1.0  # pressed 1 mm into the contact band
        xs[:, bottom[:8], 2] -= 1.0
        s0 = fem.State(x=jnp.asarray(xs), v=jnp.zeros_like(jnp.asarray(xs)), t=jnp.zeros(64),
                       tension=jnp.zeros((64, 0)), contact=jnp.zeros_like(jnp.asarray(xs)))
        a = step(body, p, s0, jnp.zeros((64, 0)))
        ref = step(body.replace(contact_roaming_share=1.0), p, s0, jnp.zeros((64, 0)))
        np.testing.assert_allclose(np.asarray(a.x), np.asarray(ref.x), atol=1e-9)
        assert float(a.diag.residual.max()) < 1e-3


@pytest.mark.compile_bound
def test_smooth_contact_jit_vmap_and_gradients_match_central_differences(jit_once):
    """jit == eager, a batch over μ == one copy at a time, and the gradient of the distance
    slid in 25 steps with respect to μ, E and the initial speed equals central differences
    (float64): the smooth step is differentiable everywhere, landing and sliding included."""
    b, p, n, down = _block(30.0, 0.3, drop=1.0)
    s0 = fem.init_state(b)
    s0 = s0.replace(v=s0.v + 50.0 * jnp.asarray(down))
    one, many = jax.jit(fem.step), jax.jit(fem.step_batch)
    s1 = one(b, p, s0, jnp.zeros(0))
    s_e = fem.step(b, p, s0, jnp.zeros(0))
    np.testing.assert_allclose(np.asarray(s1.x), np.asarray(s_e.x), atol=1e-9)
    # a batch over μ == one copy at a time (5 steps, the compiled steps reused)
    mus = jnp.asarray([0.2, 0.3, 0.9])
    sb = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (3,) + a.shape), s0)
    singles = [s0] * 3
    for _ in range(5):
        sb = many(b, p.replace(friction=mus), sb, jnp.zeros((3, 0)))
        singles = [one(b, p.replace(friction=mus[i]), singles[i], jnp.zeros(0))
                   for i in range(3)]
    for i in range(3):
        np.testing.assert_allclose(np.asarray(sb.x[i]), np.asarray(singles[i].x), atol=1e-7)

    def slid(mu, E, speed):
        s = s0.replace(v=fem.init_state(b).v + speed * jnp.asarray(down))
        fin, _ = fem.rollout(b, p.replace(friction=mu, E=E), s, jnp.zeros((25, 0)),
                             save_every=25)
        return jnp.mean(fin.x, 0) @ jnp.asarray(down)

    args = (0.3, float(p.E), 50.0)
    grads = jit_once(jax.grad(slid, argnums=(0, 1, 2)))(*args)
    f = jit_once(slid)
    for i, (g, h) in enumerate(zip(grads, (1e-5, 1.0, 1e-3), strict=True)):
        hi = list(args)
        lo = list(args)
        hi[i] += h
        lo[i] -= h
        fd = (f(*hi) - f(*lo)) / (2 * h)
        assert np.isfinite(float(g))
        assert float(g) == pytest.approx(float(fd), rel=1e-4, abs=1e-9)
    # and close to the rigid block's: d/dμ of ½ (g sin θ − μ g cos θ) t² ≈ −½ g cos θ t²
    assert float(grads[0]) == pytest.approx(-0.5 * G * np.cos(np.deg2rad(30.0)) * 0.25**2,
                                            rel=0.1)


@pytest.mark.compile_bound
def test_smooth_robot_stands_at_the_contact_distance_and_holds_a_25_degree_slope(
        smooth_robot, rollout_fn):
    sc = smooth_robot
    s0 = sc.settled
    # one linear solve per step: no second contact pass (and no force-limit re-solve at rest)
    assert sc.body.config.floor.smooth
    _, traj = rollout_fn(sc.body, sc.params, s0, jnp.zeros((200, 9), jnp.float32),
                         save_every=10)
    p0 = np.asarray(sc.pose(s0.x).position)
    assert np.linalg.norm(np.asarray(sc.pose(traj.x).position) - p0, axis=-1).max() < 0.1
    gaps = np.asarray(sc.body.config.floor.gap(traj.x))
    assert -1.0 < gaps.min() < 0.0  # within 1 mm of the 5 mm contact distance
    f = np.asarray(traj.contact[-1]).sum(0)
    assert f == pytest.approx([0.0, 0.0, 2.0 * G], abs=0.01 * 2.0 * G)
    loaded = np.flatnonzero(np.asarray(traj.contact[-1])[:, 2] > 0)
    assert set(loaded) <= set(sc.body.node_set("feet"))
    # the floor tilted by 25° (gravity turned instead): μ = 5 holds the robot, it creeps
    # below 1 mm in 2 s
    th = np.deg2rad(25.0)
    p = sc.params.replace(gravity=jnp.asarray([G * np.sin(th), 0.0, -G * np.cos(th)],
                                              jnp.float32))
    _, traj = rollout_fn(sc.body, p, s0, jnp.zeros((200, 9), jnp.float32), save_every=10)
    tips = np.concatenate([sc.body.node_set(f"leg{i}_tip") for i in range(3)])
    x = np.asarray(traj.x)
    assert np.abs(x[-1, tips, :2] - x[4, tips, :2]).max() < 1.0
    assert np.isfinite(x).all()


@pytest.mark.compile_bound
def test_smooth_robot_force_limit_is_decided_from_the_last_step(smooth_robot, rollout_fn):
    """One solve per step: a cable beyond the actuator's force limit exceeds it for one step
    (the reported tension says so), is then held at exactly the limit while short of its
    target, and returns to length control once its command is released."""
    sc = smooth_robot
    tmax = sc.body.config.max_cable_tension
    u = np.zeros((60, 9), np.float32)
    u[:, 0:3] = 25.0  # leg 0 contracts as hard as it can: far beyond 100 N
    u[30:, 0] = 0.0
    _, traj = rollout_fn(sc.body, sc.params, sc.settled, jnp.asarray(u))
    t = np.asarray(traj.tension)
    over = np.abs(t) > tmax * (1 + 1e-5)
    assert over[0, :3].all() and over.sum() == 3  # the first step only
    np.testing.assert_allclose(t[1:30, :3], tmax, rtol=1e-6)
    assert np.all(np.abs(t[31:, 0]) < tmax)  # released: length control again
    np.testing.assert_allclose(t[31:, 1:3], tmax, rtol=1e-6)
    assert np.isfinite(np.asarray(traj.x)).all()
