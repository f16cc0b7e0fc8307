"""Floor contact with Coulomb friction, the tripod scene and its pose read-out."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tripod import fem
from tripod.fem import fused, operators, solver
from tripod.fem.mesh import box_mesh
from tripod.robot import geometry as geo
from tripod.robot.pose import fit_pose, rotation_zyx
from tripod.robot.scenes import tripod_scene

G = 9810.0


def _block_on_incline(theta_deg, mu, touchdown=None, cg=4, drop=2.0, model="projected"):
    """A 40×40×20 mm, 0.1 kg block ``drop`` mm above a floor tilted by theta about y, with
    friction ``model`` (``Floor.friction_model``)."""
    th = np.deg2rad(theta_deg)
    rot = np.array([[np.cos(th), 0, -np.sin(th)], [0, 1, 0], [np.sin(th), 0, np.cos(th)]])
    n = rot @ [0.0, 0.0, 1.0]
    m = box_mesh((40.0, 40.0, 20.0), (2, 2, 2), origin=(-20.0, -20.0, 0.0))
    m = m.transformed(rotation=rot, translation=n * (5.0 + drop))
    floor = fem.Floor(height=0.0, normal=tuple(n), distance=5.0, touchdown_slip_speed=touchdown,
                      friction_model=model)
    p = fem.Params.create(mass=0.1, friction=mu)
    b = fem.make_body(m, config=fem.SimConfig(floor=floor, cg_iters=cg), params=p,
                      contact_slots=16)
    g = np.array([0.0, 0.0, -G])
    gt = g - n * (g @ n)
    down = gt / max(np.linalg.norm(gt), 1e-12) if theta_deg else np.array([1.0, 0, 0])
    return b, p, n, down


@pytest.fixture(scope="module")
def rollout_fn():
    return jax.jit(fem.rollout, static_argnames=("batched", "remat", "save_every"))


MODELS = ["projected", "lagged"]


@pytest.mark.compile_bound
@pytest.mark.parametrize("model", MODELS)
@pytest.mark.parametrize("theta", [20.0, 35.0])
def test_block_on_incline_sticks_below_and_slides_above_friction_angle(theta, model,
                                                                       rollout_fn):
    mu = 0.5  # friction angle 26.6°
    b, p, n, down = _block_on_incline(theta, mu, model=model)
    _, traj = rollout_fn(b, p, fem.init_state(b), jnp.zeros((150, 0)))
    com = np.asarray(traj.x).mean(1)
    s = (com - com[0]) @ down
    t = np.arange(1, 151) * 0.01
    sel = slice(50, 150)  # after landing
    coef = np.polyfit(t[sel], s[sel], 2)
    accel = 2 * coef[0]
    expected = G * (np.sin(np.deg2rad(theta)) - mu * np.cos(np.deg2rad(theta)))
    gaps = np.asarray(traj.x[-1]) @ n - 5.0
    assert gaps.min() > -0.5
    if expected < 0:  # sticks: no creep after landing, not even 10 µm
        assert abs(s[-1] - s[50]) < 0.01
    else:
        assert accel == pytest.approx(expected, rel=0.10)
        # the floor carries the normal load and μ times it along the slope
        f = np.asarray(traj.contact[-1]).sum(0)
        assert f @ n == pytest.approx(0.1 * G * np.cos(np.deg2rad(theta)), rel=0.02)


@pytest.mark.compile_bound
@pytest.mark.parametrize("model", MODELS)
def test_sliding_block_decelerates_at_mu_g_then_sticks(model, rollout_fn):
    mu = 0.5
    b, p, n, _ = _block_on_incline(0.0, mu, touchdown=50.0, drop=0.0,
                                   model=model)  # sliding, no impact
    s0 = fem.init_state(b)
    s0 = s0.replace(v=s0.v.at[:, 0].set(500.0))
    _, traj = rollout_fn(b, p, s0, jnp.zeros((40, 0)))
    vel = np.asarray(traj.v).mean(1)[:, 0]
    # kinetic friction from the first step with a normal force: v drops by μ g h per step
    decel = -np.polyfit(np.arange(1, 9) * 0.01, vel[1:9], 1)[0]
    assert decel == pytest.approx(mu * G, rel=0.02)
    f = np.asarray(traj.contact[5]).sum(0)
    assert f == pytest.approx([-mu * 0.1 * G, 0.0, 0.1 * G], abs=0.01 * 0.1 * G)
    assert np.abs(np.asarray(traj.v[-1])).max() < 0.01  # then it sticks (elastic ringing only)


@pytest.fixture(scope="module")
def tripod32():
    return tripod_scene("tripod_coarse", dtype=jnp.float32)


@pytest.mark.compile_bound
def test_tripod_settles_and_stands_still(tripod32, rollout_fn):
    sc = tripod32
    s0 = sc.settled
    assert float(s0.t) == 0.0
    _, traj = rollout_fn(sc.body, sc.params, s0, jnp.zeros((500, 9), jnp.float32),
                         save_every=50)
    p0 = np.asarray(sc.pose(s0.x).position)
    drift = np.linalg.norm(np.asarray(sc.pose(traj.x).position) - p0, axis=-1).max()
    assert drift < 0.1
    gaps = sc.body.config.floor.gap(traj.x)
    assert float(gaps.min()) > -0.5
    # the floor carries exactly the weight, at the feet only
    f = np.asarray(traj.contact[-1])
    assert f.sum(0) == pytest.approx([0.0, 0.0, 2.0 * G], abs=0.01 * 2.0 * G)
    loaded = np.flatnonzero(f[:, 2] > 0)
    assert set(loaded) <= set(sc.body.node_set("feet"))
    # resting 5 mm above the floor plane (SOFA's contact distance)
    assert float(np.asarray(traj.x[-1])[:, 2].min()) == pytest.approx(-195.0, abs=0.5)


def test_tripod_static_friction_holds_a_sideways_load(tripod32, rollout_fn):
    sc = tripod32
    p = sc.params.replace(gravity=jnp.asarray([0.3 * G, 0.0, -G], jnp.float32))  # tan = 0.3 < 5
    # 5 s saved every 0.5 s: the settling test's compiled rollout (gravity is a parameter)
    _, traj = rollout_fn(sc.body, p, sc.settled, jnp.zeros((500, 9), jnp.float32),
                         save_every=50)
    tips = np.concatenate([sc.body.node_set(f"leg{i}_tip") for i in range(3)])
    x = np.asarray(traj.x)
    creep = np.abs(x[-1, tips, :2] - x[1, tips, :2]).max()  # from 1 s to 5 s
    assert creep < 0.01
    f = np.asarray(traj.contact[-1]).sum(0)
    assert f[0] == pytest.approx(-0.3 * G * 2.0, rel=0.01)
    # the projected contact keeps every node's friction within its cone (to round-off)
    assert float(np.max(np.asarray(traj.diag.friction_excess))) < 1e-5


@pytest.mark.compile_bound
def test_contact_jit_vmap_and_derivative(rollout_fn, jit_once):
    jax.config.update("jax_enable_x64", True)
    b, p, n, down = _block_on_incline(35.0, 0.5)
    # start sliding down the slope, resting on it
    s0 = fem.init_state(b)
    s0 = s0.replace(x=s0.x - jnp.asarray(n) * 2.0)
    s1 = jax.jit(fem.step)(b, p, s0, jnp.zeros(0))
    s_e = fem.step(b, p, s0, jnp.zeros(0))
    np.testing.assert_allclose(np.asarray(s1.x), np.asarray(s_e.x), atol=1e-9)
    # vmap over μ == python loop, over the 150 steps of the incline tests above (whose
    # compiled rollout the loop reuses)
    mus = jnp.asarray([0.3, 0.5, 0.9])
    sb = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (3,) + a.shape), s0)
    pb = p.replace(friction=mus)
    _, tb = rollout_fn(b, pb, sb, jnp.zeros((150, 3, 0)), batched=True)
    for i in range(3):
        _, ti = rollout_fn(b, p.replace(friction=mus[i]), s0, jnp.zeros((150, 0)))
        np.testing.assert_allclose(np.asarray(tb.x[:, i]), np.asarray(ti.x), atol=1e-7)

    # d(distance slid in 50 steps)/dμ by forward mode: finite, equal to central differences,
    # and close to the rigid-block value (reverse mode: the slow tier's test below)
    slid, fd = _slid_and_central_difference(rollout_fn, b, p, s0, down)
    _, d = jit_once(lambda mu: jax.jvp(slid, (mu,), (jnp.ones_like(mu),)))(0.3)
    _check_slid_derivative(d, fd)


def _slid_and_central_difference(rollout_fn, b, p, s0, down):
    """The distance slid in 50 steps as a function of μ, and its central difference at μ = 0.3
    (from the incline tests' compiled 150-step rollout, step 50 of 150)."""
    def slid(mu):
        fin, _ = fem.rollout(b, p.replace(friction=mu), s0, jnp.zeros((50, 0)),
                             save_every=50)
        return jnp.mean(fin.x, 0) @ jnp.asarray(down)

    def slid_fd(mu):
        _, tr = rollout_fn(b, p.replace(friction=mu), s0, jnp.zeros((150, 0)))
        return float(jnp.mean(tr.x[49], 0) @ jnp.asarray(down))

    eps = 1e-5
    mu_fd = jnp.asarray([0.3 + eps, 0.3 - eps])  # typed like mus[i]: no new compilation
    return slid, (slid_fd(mu_fd[0]) - slid_fd(mu_fd[1])) / (2 * eps)


def _check_slid_derivative(d, fd):
    """Equal to central differences, and close to the rigid block's −½ g cos θ t². (At μ = 0.5
    a stick/slide switch of some node sits right at the evaluation point, a jump: the step is
    differentiable almost everywhere.)"""
    assert np.isfinite(float(d))
    assert float(d) == pytest.approx(float(fd), rel=1e-5)
    rigid = -0.5 * G * np.cos(np.deg2rad(35.0)) * 0.5**2
    assert float(d) == pytest.approx(rigid, rel=0.05)


@pytest.mark.slow
def test_contact_gradient_by_reverse_mode(rollout_fn, jit_once):
    """The same derivative as the test above by reverse mode (``jax.grad``; its program at
    -O0, ``jit_once``: the test 34 s against 48 s at the default level, alone on the VM)."""
    jax.config.update("jax_enable_x64", True)
    b, p, n, down = _block_on_incline(35.0, 0.5)
    s0 = fem.init_state(b)
    s0 = s0.replace(x=s0.x - jnp.asarray(n) * 2.0)
    slid, fd = _slid_and_central_difference(rollout_fn, b, p, s0, down)
    _check_slid_derivative(jit_once(jax.grad(slid))(0.3), fd)


def _tripod_height(sc):
    """The platform height after 50 steps of a ramped cable-0 command, as a function of E."""
    u = jnp.zeros((50, 9), jnp.float32).at[:, 0].set(jnp.linspace(0, 5.0, 50, dtype=jnp.float32))

    def height(E):
        fin, _ = fem.rollout(sc.body, sc.params.replace(E=E), sc.settled, u, save_every=50)
        return sc.pose(fin.x).position[2]

    return height


def test_tripod_derivative_through_50_steps_with_contact(tripod32, jit_once):
    """Forward mode (what system identification's Jacobians use) through the robot walking on
    the floor: finite and nonzero. (Reverse mode through the same rollout is the slow tier's
    test below. Reverse mode through contact against central differences: the smooth block's
    test in the default run, the projected block's in the slow tier.)"""
    E = jnp.float32(tripod32.params.E)
    _, dh = jit_once(lambda E: jax.jvp(_tripod_height(tripod32), (E,), (jnp.ones_like(E),)))(E)
    assert np.isfinite(float(dh)) and float(dh) != 0.0


@pytest.mark.slow
def test_tripod_gradient_through_50_steps_with_contact(tripod32, jit_once):
    """Reverse mode through the same 50 steps: finite, nonzero, and equal to forward mode
    (float32; measured −4.2028e-6 against −4.2031e-6 mm/kPa)."""
    height = _tripod_height(tripod32)
    E = jnp.float32(tripod32.params.E)
    g = jit_once(jax.grad(height))(E)
    _, dh = jit_once(lambda E: jax.jvp(height, (E,), (jnp.ones_like(E),)))(E)
    assert np.isfinite(float(g)) and float(g) != 0.0
    assert float(g) == pytest.approx(float(dh), rel=1e-3)


def test_pose_recovers_a_known_rigid_transform():
    rng = np.random.default_rng(0)
    rest = rng.uniform(-100, 100, (40, 3)) * [1, 1, 0.2]  # a flat set, like the platform
    for rpy in ([0.1, -0.2, 0.3], [0.0, 0.0, 2.5], [-0.5, 0.4, -1.0]):
        r = rotation_zyx(*rpy)
        t = np.array([12.0, -7.0, 3.0])
        x = rest @ r.T + t
        omega = np.array([0.3, -0.1, 0.7])
        vel = np.array([5.0, 1.0, -2.0])
        v = vel + np.cross(omega, x - x.mean(0))
        pose = fit_pose(rest, x, v)
        np.testing.assert_allclose(np.asarray(pose.rotation), r, atol=1e-6)
        np.testing.assert_allclose(np.asarray(pose.rpy), rpy, atol=1e-6)
        np.testing.assert_allclose(np.asarray(pose.position), rest.mean(0) @ r.T + t, atol=1e-6)
        np.testing.assert_allclose(np.asarray(pose.velocity), vel, atol=1e-6)
        np.testing.assert_allclose(np.asarray(pose.angular_velocity), omega, atol=1e-6)
    with pytest.raises(ValueError, match="fit_pose"):
        fit_pose(rest, x[:10])


def test_friction_patches():
    """Each contact node belongs to exactly one patch: the robot's legs and the platform."""
    body = tripod_scene("tripod_coarse").body
    cp, mask = np.asarray(body.contact_patch), np.asarray(body.contact_mask)
    assert cp.shape == (4, body.n_nodes)
    np.testing.assert_array_equal(cp.sum(0), mask)
    for i in range(3):
        assert set(np.flatnonzero(cp[i])) <= set(body.node_set(f"leg{i}"))
        assert set(body.node_set(f"leg{i}_tip")) <= set(np.flatnonzero(cp[i]))
    # a mesh without leg node sets (like the study's): one patch per foot, found by angle
    from tripod.robot.scenes import LEG_PATCHES, _patches, feet_nodes
    full = fem.load_mesh("tripod_coarse")
    bare = dataclasses.replace(full, node_sets={"platform": full.node_set("platform")})
    feet = _patches(bare.with_node_sets(feet=feet_nodes(bare)), LEG_PATCHES)
    assert sorted(len(f) for f in feet) == [8, 8, 8]
    owner = sorted(next(i for i in range(3) if set(f) <= set(full.node_set(f"leg{i}")))
                   for f in feet)
    assert owner == [0, 1, 2]
    m = box_mesh((10.0, 10.0, 10.0), (1, 1, 1))
    assert np.asarray(fem.make_body(m).contact_patch).shape == (1, m.n_nodes)
    assert np.asarray(fem.make_body(m, contact_patches="node").contact_patch).shape == (
        0, m.n_nodes)
    with pytest.raises(ValueError, match="contact_patches"):
        fem.make_body(m, contact_patches="feet")
    with pytest.raises(ValueError, match="no contact node"):
        fem.make_body(m, contact_nodes=[0], contact_patches=[[1]])


def test_bad_floor_config_is_rejected():
    with pytest.raises(ValueError, match="friction_model"):
        fem.Floor(friction_model="sticky")
    for k, v in (("stiffness", 0.0), ("stiff_depth", -1.0), ("slip_speed", float("nan")),
                 ("newton_margin", -1.0)):
        with pytest.raises(ValueError, match=k):
            fem.Floor(friction_model="smooth", **{k: v})
    with pytest.raises(ValueError, match="passes=2"):
        fem.Floor(passes=1)
    with pytest.raises(ValueError, match="normal"):
        fem.Floor(normal=(0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="distance"):
        fem.Floor(distance=-1.0)
    with pytest.raises(ValueError, match="implicit"):
        fem.SimConfig(floor=fem.Floor(), integrator="explicit")
    with pytest.raises(ValueError, match="friction"):
        fem.Params.create(friction=-1.0)


def test_study_robot_mesh_runs_through_the_scene_builder(reference_dir, rollout_fn):
    g = geo.TripodGeometry()
    m = fem.load_mesh(reference_dir / "robot_50mm.vtk", geometry=g,
                      cables=geo.study_tripod_cables(reference_dir / "string.json", g))
    sc = tripod_scene(m, dtype=jnp.float32, settle_steps=100, cable_max_outside=15.0)
    assert sc.body.n_nodes == 1324 and sc.body.n_cables == 9
    s = sc.settled
    pose = sc.pose(s.x, s.v)
    assert np.all(np.isfinite(np.asarray(s.x)))
    assert float(pose.position[2]) == pytest.approx(1.85, abs=3.0)  # stands like ours
    assert np.abs(np.degrees(np.asarray(pose.rpy[:2]))).max() < 1.0
    assert float(sc.body.config.floor.gap(s.x).min()) > -0.5


@pytest.mark.parametrize("kernel", ["xla", "fused"])
@pytest.mark.parametrize("roaming", [0, 4])
def test_contact_slot_correction_is_exact_at_large_batches(roaming, kernel):
    """The Woodbury slot correction on (3, N, M, B) columns at B = 512 against float64 numpy,
    without and with roaming slots (the last ``roaming`` slots, whose P0 columns are per
    copy), with XLA's triangular products and with the C++ slot solve. A broadcast
    multiply-and-sum here was miscompiled by XLA CPU (jaxlib 0.10.2, jax-ml/jax #39103) for
    B >= ~400: copies stopped being independent. Must fail if that comes back."""
    from tripod.fem.precond import SlotCorrection as _SlotCorrection

    if kernel == "fused" and fused.resolve("auto") != "fused":
        pytest.skip("the fused kernels do not build here")

    rng = np.random.default_rng(0)
    n, f, m, b = 40, 32, 9, 512
    sc = object.__new__(_SlotCorrection)
    sc.idx = jnp.asarray(np.stack([rng.permutation(n)[:f] for _ in range(b)], 1), jnp.int32)
    sc.l_inv = jnp.asarray(np.tril(rng.normal(size=(b, 3 * f, 3 * f))), jnp.float32)
    sc.proj = jnp.asarray(rng.normal(size=(3, 3, f, b)), jnp.float32)
    sc.rs = jnp.asarray(rng.normal(size=(3, 3, f, b)), jnp.float32)
    sc.p0s = jnp.asarray(rng.normal(size=(3 * n, 3 * n)) / n, jnp.float32)
    sc.loc = sc.idx[:f - roaming]  # the slot candidates are all n nodes
    sc.static = False  # slots chosen per copy (F < S)
    sc.fused = kernel == "fused"
    sc.n_roam = roaming
    sc.cols_r = jnp.asarray(rng.normal(size=(b, 3 * roaming, 3 * n)) / n, jnp.float32)
    R = jnp.asarray(rng.normal(size=(3, 3, n, b)), jnp.float32)
    a = jnp.asarray(rng.normal(size=(3, n, m, b)), jnp.float32)
    out = np.asarray(jax.jit(sc.correction)(a, R))

    A, P, Rs, Li, Rn = (np.asarray(t, np.float64) for t in (a, sc.proj, sc.rs, sc.l_inv, R))
    idx = np.asarray(sc.idx)
    ref = np.zeros_like(A)
    for k in range(b):  # one copy at a time, plain numpy
        g = A[..., k][:, idx[:, k]]  # (3, F, M)
        ca = np.einsum("abf,bfm->afm", P[..., k], g).reshape(3 * f, m)
        y = (Li[k].T @ (Li[k] @ ca)).reshape(3, f, m)  # W⁻¹ = L⁻ᵀ L⁻¹
        q = np.einsum("baf,bfm->afm", Rs[..., k], np.einsum("abf,bfm->afm", P[..., k], y))
        f0 = f - roaming
        field = np.zeros((3, n, m))
        np.add.at(field, (slice(None), idx[:f0, k]), q[:, :f0])
        z = (np.asarray(sc.p0s, np.float64) @ field.reshape(3 * n, m)).reshape(3, n, m)
        z += (np.asarray(sc.cols_r[k], np.float64).T
              @ q[:, f0:].reshape(3 * roaming, m)).reshape(3, n, m)
        ref[..., k] = np.einsum("abn,bnm->anm", Rn[..., k], z)
    np.testing.assert_allclose(out, ref, atol=2e-3 * np.abs(ref).max())


@pytest.mark.compile_bound
def test_robot_copies_are_independent_of_the_batch_size(tripod32):
    """vmap == loop at scale: 8 copies alone and the same 8 tiled into a batch of 512 take the
    same step on the floor (contacts, friction, cables). Before the fix above, B = 512 moved
    nodes by 27 mm and inverted elements within two steps."""
    sc = tripod32
    rng = np.random.default_rng(1)
    # small commands: no actuator saturates (commands of a few mm hit the 100 N limit at once,
    # and that second solve amplifies round-off to ~0.1 mm between batch sizes, see README)
    u8 = jnp.asarray(rng.uniform(0.0, 0.5, (8, sc.body.n_cables)), jnp.float32)
    step = jax.jit(lambda s, u: fem.step_batch(sc.body, sc.params, s, u))

    def run(b):
        s = jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (b,) + a.shape), sc.settled)
        for _ in range(2):
            s = step(s, jnp.tile(u8, (b // 8, 1)))
        return np.asarray(s.x)

    x8, x512 = run(8), run(512)
    np.testing.assert_array_equal(x512[8:16], x512[:8])  # tiled copies stay identical
    assert np.abs(x512[:8] - x8).max() < 1e-3  # mm; float32 round-off only
    assert float(jnp.min(fem.min_volume_ratio(sc.body, jnp.asarray(x512)))) > 0.5


def _two_copy_contacts(floor, bottom, n: int):
    """A constraint-contact set of two copies on the nodes ``bottom`` (16 of them): copy 0
    with 10 contacts, 6 of them sliding; copy 1 with 11, all sticking."""
    act = np.zeros((n, 2))
    act[bottom[:10], 0] = 1.0
    act[bottom[4:15], 1] = 1.0
    stick = act.copy()
    stick[bottom[:6], 0] = 0.0
    zeros = jnp.zeros((3, n, 2))
    return fem.contact.ContactSet(normal=floor.normal, act=jnp.asarray(act),
                                  stick=jnp.asarray(stick), slide=jnp.asarray(act - stick),
                                  delta0=zeros, friction=zeros, fric_dir=zeros,
                                  fn_prev=jnp.zeros((n, 2)))


@pytest.mark.compile_bound
def test_slot_corrected_preconditioner_is_the_exact_constrained_inverse():
    """At the nominal rest state (R = I, A = A0) the preconditioner with the Woodbury slot
    correction inverts the contact-constrained system exactly when every contact sits in a
    slot: P_c A p = p for p in the unconstrained space, sticking and sliding contacts alike.
    Slots are chosen among a static candidate set (the bottom face here, like the robot's
    feet); a contact outside the set is still constrained, but then P_c is no inverse. Many
    columns at once equal the columns one by one."""

    m = box_mesh((40.0, 40.0, 20.0), (3, 3, 2))
    bottom = np.flatnonzero(m.nodes[:, 2] < 1e-9)  # 16 nodes
    floor = fem.Floor(height=-5.0, distance=5.0)
    p = fem.Params.create(mass=0.1)
    body = fem.make_body(m, config=fem.SimConfig(floor=floor), params=p, contact_slots=12,
                         contact_slot_nodes=bottom)
    assert body.slot_nodes.shape == (16,) and body.contact_slots == 12
    n, b = body.n_nodes, 2
    x = jnp.broadcast_to(body.rest_x.T[:, :, None], (3, n, b))
    cs = _two_copy_contacts(floor, bottom, n)
    ops = operators.Ops(body, operators.batched_params(p, b, jnp.float64), x, None, cs)
    v = ops.keep(jax.random.normal(jax.random.PRNGKey(0), (3, n, b), jnp.float64))
    back = ops.precond(ops.keep(ops.system(v)))
    np.testing.assert_allclose(np.asarray(back), np.asarray(v), atol=1e-9 * float(
        jnp.abs(v).max()))
    # many columns at once (the cables' P Jᵀ: its own code path) equal the columns one by one
    cols = jax.random.normal(jax.random.PRNGKey(1), (3, n, 4, b), jnp.float64)
    one_by_one = jnp.stack([ops.precond(cols[:, :, j]) for j in range(4)], 2)
    np.testing.assert_allclose(np.asarray(ops.precond(cols)), np.asarray(one_by_one),
                               atol=1e-12 * float(jnp.abs(one_by_one).max()))
    # without the correction it is no inverse on the constrained space
    plain = dataclasses.replace(body, contact_slots=0)
    ops0 = operators.Ops(plain, operators.batched_params(p, b, jnp.float64), x, None, cs)
    assert float(jnp.abs(ops0.precond(ops0.keep(ops0.system(v))) - v).max()) > 1e-3 * float(
        jnp.abs(v).max())


def test_slot_correction_on_the_two_level_preconditioner_inverts_its_constrained_matrix():
    """The two-level preconditioner (meshes above the dense limit) takes contact slots too:
    P_tl is not A0⁻¹, so the Woodbury-corrected P_c is the exact inverse of P_tl⁻¹ restricted to
    the unconstrained space, P_c S P_tl⁻¹ v = v for v there, sticking and sliding contacts
    alike (its slot columns come from P_tl, not from a dense inverse)."""
    m = box_mesh((40.0, 40.0, 20.0), (3, 3, 2))
    bottom = np.flatnonzero(m.nodes[:, 2] < 1e-9)  # 16 nodes
    floor = fem.Floor(height=-5.0, distance=5.0)
    p = fem.Params.create(mass=0.1)
    cfg = fem.SimConfig(floor=floor, preconditioner="two_level", coarse_modes=8)
    body = fem.make_body(m, config=cfg, params=p, contact_slots=12, contact_slot_nodes=bottom)
    assert not body.dense_precond and body.contact_slots == 12
    n, b = body.n_nodes, 2
    x = jnp.broadcast_to(body.rest_x.T[:, :, None], (3, n, b))
    # P_tl as a matrix (no contacts), and its inverse
    eye = jnp.eye(3 * n).reshape(3, n, 3 * n)
    free = dataclasses.replace(body, contact_slots=0)
    ops_free = operators.Ops(free, operators.batched_params(p, 3 * n, jnp.float64),
                             jnp.broadcast_to(body.rest_x.T[:, :, None], (3, n, 3 * n)))
    p_tl = np.asarray(ops_free.precond(eye)).reshape(3 * n, 3 * n)
    np.testing.assert_allclose(p_tl, p_tl.T, atol=1e-12 * np.abs(p_tl).max())
    b_tl = np.linalg.inv(p_tl)
    cs = _two_copy_contacts(floor, bottom, n)
    ops = operators.Ops(body, operators.batched_params(p, b, jnp.float64), x, None, cs)
    v = ops.keep(jax.random.normal(jax.random.PRNGKey(0), (3, n, b), jnp.float64))
    bv = jnp.einsum("ij,jb->ib", b_tl, v.reshape(3 * n, b)).reshape(3, n, b)
    back = ops.precond(ops.keep(bv))
    np.testing.assert_allclose(np.asarray(back), np.asarray(v), atol=1e-9 * float(
        jnp.abs(v).max()))
    ops0 = operators.Ops(free, operators.batched_params(p, b, jnp.float64), x, None, cs)
    assert float(jnp.abs(ops0.precond(ops0.keep(bv)) - v).max()) > 1e-3 * float(
        jnp.abs(v).max())


@pytest.mark.compile_bound
def test_cable_columns_from_per_cable_blocks_match_the_full_preconditioner(tripod32):
    """P Jᵀ of the nine cables, computed from each cable's own block of P0 columns, equals the
    preconditioner applied to the full Jᵀ columns (filter, rotation, shared P0, slot
    correction), with contacts on the feet where the cables are anchored, for a settled copy
    and one turned by 30° (node frames ≠ I)."""
    from tripod.fem import cables as cab
    from tripod.fem import contact as con

    sc = tripod32
    body, s = sc.body, sc.settled
    c, si = np.cos(np.pi / 6), np.sin(np.pi / 6)
    rot = jnp.asarray([[c, -si, 0.0], [si, c, 0.0], [0.0, 0.0, 1.0]], jnp.float32)
    x = jnp.stack([s.x.T, (s.x @ rot.T).T], -1)  # (3, N, 2)
    f = jnp.stack([s.contact.T, (s.contact @ rot.T).T], -1)
    pb = operators.batched_params(sc.params, 2, jnp.float32)
    cs = con.candidates(body.config.floor, body.contact_mask, x, jnp.zeros_like(x), f,
                        pb["friction"], body.config.dt)
    act_nodes = np.flatnonzero(np.asarray(cs.act).max(1))
    assert len(np.intersect1d(act_nodes, np.asarray(body.cable_block_nodes))) >= 6
    ops = operators.Ops(body, pb, x, None, cs)
    _, grad = cab.lengths_and_tangents(x, body.cable_nodes, body.cable_w, body.cable_seg)
    active = jnp.ones((body.n_cables, 2), jnp.float32)
    pcols, w = solver.cable_columns(ops, grad, active)
    full = cab.jac_transpose_columns(grad, body.cable_nodes, body.cable_w, active,
                                     body.n_nodes)
    ref = ops.precond(full)  # (3, N, C, B)
    scale = float(jnp.abs(ref).max())
    np.testing.assert_allclose(np.asarray(pcols), np.asarray(ref), atol=2e-5 * scale)
    w_ref = jnp.moveaxis(cab.jac_apply_columns(grad, body.cable_nodes, body.cable_w, ref), -1, 0)
    np.testing.assert_allclose(np.asarray(w), np.asarray(w_ref), rtol=2e-4,
                               atol=2e-5 * float(jnp.abs(w_ref).max()))


@pytest.mark.compile_bound
def test_the_last_cg_iteration_takes_its_multipliers_from_the_held_columns(monkeypatch):
    """The fixed-count projected CG skips its last preconditioner application: the last
    multipliers come from the preconditioned cable columns held, J P r = (P Jᵀ)ᵀ r, which
    needs P symmetric (filter, node frames, shared P0, contact-slot correction). In float64,
    with contacts on the feet and a copy turned by 30°, δ, μ and the residual equal those of
    a solve whose last iteration applies P, to round-off; a solve one iteration shorter is
    far from both (the comparison can tell)."""
    from tripod.fem import cables as cab
    from tripod.fem import contact as con

    sc = tripod_scene("tripod_coarse")  # float64; no settling needed
    body = sc.body
    c, si = np.cos(np.pi / 6), np.sin(np.pi / 6)
    rot = np.asarray([[c, -si, 0.0], [si, c, 0.0], [0.0, 0.0, 1.0]])
    sx = np.asarray(body.rest_x)
    rng = np.random.default_rng(3)
    # deformed (node noise of 2 mm), so that P is far from A⁻¹ and CG takes all 4 iterations
    x = jnp.asarray(np.stack([sx.T, (sx @ rot.T).T], -1)
                    + rng.normal(0.0, 2.0, (3, sx.shape[0], 2)))  # (3, N, 2)
    # last step's compressive force on the 30 lowest surface nodes: contacts on the feet
    mask = np.asarray(body.contact_mask) > 0
    low = np.flatnonzero(mask)[np.argsort(sx[mask, 2])[:30]]
    f = np.zeros((3, sx.shape[0], 2))
    f[2, low] = 1.0
    f = jnp.asarray(f)
    pb = operators.batched_params(sc.params, 2, jnp.float64)
    noise = jnp.asarray(rng.normal(0.0, 1.0, (3, body.n_nodes, 2)))
    cc = jnp.asarray(rng.normal(0.0, 0.1, (body.n_cables, 2)))
    active = jnp.asarray((rng.uniform(size=(body.n_cables, 2)) < 0.7).astype(np.float64))

    full_pcg = solver.pcg

    @jax.jit  # one program (eagerly the three solves took 20 s)
    def solve(x, f, noise, cc, active):
        cs = con.candidates(body.config.floor, body.contact_mask, x, jnp.zeros_like(x), f,
                            pb["friction"], body.config.dt)
        ops = operators.Ops(body, pb, x, None, cs)
        assert ops.slots is not None
        _, grad = cab.lengths_and_tangents(x, body.cable_nodes, body.cable_w, body.cable_seg)
        rhs = ops.keep(noise)
        new = solver.kkt_solve(ops, grad, rhs, cc, active, 4)
        with monkeypatch.context() as m:
            m.setattr(solver, "pcg", lambda *a: full_pcg(*a[:6]))  # no split_last
            old = solver.kkt_solve(ops, grad, rhs, cc, active, 4)
            short = solver.kkt_solve(ops, grad, rhs, cc, active, 3)
        return new, old, short, cs.act

    new, old, short, act = solve(x, f, noise, cc, active)
    assert int(np.asarray(act).sum()) >= 12
    for a, b, sh in zip(new[:3], old[:3], short[:3], strict=True):
        scale = float(jnp.abs(b).max())
        np.testing.assert_allclose(np.asarray(a), np.asarray(b), atol=1e-10 * scale)
        assert float(jnp.abs(sh - b).max()) > 1e-4 * scale
    np.testing.assert_array_equal(np.asarray(new[3]), np.asarray(old[3]))
