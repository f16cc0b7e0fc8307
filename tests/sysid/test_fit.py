"""System identification fits: gradients, recovery of known parameters, optimizers."""


import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tripod import sysid
from tripod.robot import scenes as sysid_scenes


def test_loss_gradient_matches_central_differences(jit_once):
    """d loss / d(E, ν, μ-free offsets) through a short dynamic leg rollout, float64."""
    exp = sysid.generate("leg", "dynamic", dict(E=12000.0, nu=0.15), rows=12, seed=0,
                         cg_iters=8)
    model = sysid.build_model(exp, cg_iters=4)
    assert model.body.rest_x.dtype == jnp.float64
    base = sysid.nominal_values(model)

    def loss(p):
        vals = dict(base, E=p[0], nu=p[1], offsets=p[2:5])
        return 0.5 * jnp.mean(sysid.residuals(model, vals) ** 2)

    p0 = jnp.array([14000.0, 0.1, 0.3, -0.2, 0.1])
    g = np.asarray(jit_once(jax.grad(loss))(p0))
    lf = jit_once(loss)
    for i, h in enumerate([1.0, 1e-4, 1e-4, 1e-4, 1e-4]):
        e = jnp.zeros(5).at[i].set(h)
        fd = (float(lf(p0 + e)) - float(lf(p0 - e))) / (2 * h)
        assert g[i] == pytest.approx(fd, rel=1e-4, abs=1e-9 * abs(float(lf(p0))) / h)


@pytest.mark.compile_bound
def test_split_jacobian_equals_forward_mode_through_everything(tmp_path, jit_once):
    """The fit's Jacobian pushes only the simulation's parameters (E, cable offsets) through
    the rollout and the observation ones (camera frame, clock, marker offsets) through the
    camera model alone; it equals ``jax.jacfwd`` of the whole residual (float64)."""
    _, cmds = sysid.experiment_design.candidate_commands("leg", "displacement", 6, 2, 15.0,
                                                         seed=0)
    setup = sysid.generate_lab(tmp_path / "lab", "leg", dict(E=12000.0), commands=cmds, rows=6,
                               rate=150.0, rotation=(0.1, 0.2, -0.1), translation=(5, 6, 7),
                               time_offset=0.004, marker_error=0.5, cg_iters=4)
    model = sysid.build_model(sysid.read_data(setup), cg_iters=4)
    names = ("E", "offsets", "frame_rotation", "time_shift", "marker_offsets")
    vals = dict(sysid.nominal_values(model), frame_rotation=np.array([0.1, 0.2, -0.1]),
                frame_translation=np.array([5.0, 6.0, 7.0]), time_shift=0.003,
                marker_offsets=np.full((21, 3), 0.2), offsets=np.array([0.1, -0.2, 0.3]))
    shapes = [model.shape(k) for k in names]
    sizes = [int(np.prod(s)) for s in shapes]
    cut = np.cumsum([0] + sizes)

    def values(p):
        return dict(vals, **{k: p[cut[i]:cut[i + 1]].reshape(shapes[i])
                             for i, k in enumerate(names)})

    p0 = jnp.concatenate([jnp.asarray(vals[k], jnp.float64).reshape(-1) for k in names])
    sim_idx = np.arange(cut[2])  # E and the cable offsets
    r, J = jit_once(lambda p: sysid.model.jacobian(
        lambda q: sysid.model.simulate_raw(model, values(q)),
        lambda q, s: sysid.model.residuals_of(model, values(q), *s), p, sim_idx))(p0)
    J_ref = jit_once(jax.jacfwd(lambda p: sysid.residuals(model, values(p))))(p0)
    np.testing.assert_allclose(r, sysid.residuals(model, values(p0)), rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(J, J_ref, rtol=1e-9, atol=1e-9 * float(jnp.max(jnp.abs(J_ref))))
    assert J.shape == (r.size, sum(sizes)) and float(jnp.max(jnp.abs(J[:, cut[4]:]))) > 0


@pytest.mark.slow
def test_static_leg_fit_recovers_E_and_nu_from_3x_away(static_exp):
    model = sysid.build_model(static_exp, dtype=jnp.float32)  # as the CLI fits
    cfg = sysid.FitConfig(fit=("E", "nu"), init=dict(E=27000.0, nu=0.0822), starts=2,
                          max_iters=30)
    res = sysid.fit(model, cfg, progress=False)
    assert res.values["E"] == pytest.approx(9000.0, rel=0.02)
    assert abs(res.values["nu"] - 0.22) < 0.02
    # the Gauss–Newton 1σ is consistent with the error and the noise is recovered
    assert 0.5 < res.reduced_chi2 < 1.5
    assert abs(res.values["E"] - 9000.0) < 5 * res.sigma["E"]
    assert res.loss < 1e-3 * res.history[0].max()
    assert res.gn_gain < 1.0  # a Gauss–Newton step from the result would gain < 1 in χ²


@pytest.mark.slow
def test_dynamic_leg_fit_without_tensions_recovers_E():
    """Dynamic data alone (markers only, no tensions) identifies E through the transient: the
    fit is consistent with the truth within 3σ and σ_E is about 1 % (with tensions it is
    0.03 %, see experiments/sysid/validation-cpu-2core.json). A 200-row validation (slow tier);
    the default run fits dynamic lab data in the two-lab test and checks the dynamic loss's
    gradient against central differences."""
    exp = sysid.generate("leg", "dynamic", dict(E=12000.0, nu=0.25), rows=200, seed=5,
                         with_tensions=False)
    model = sysid.build_model(exp, dtype=jnp.float32)
    cfg = sysid.FitConfig(fit=("E", "nu"), init=dict(E=36000.0, nu=0.0822), starts=2,
                          max_iters=30)
    res = sysid.fit(model, cfg, progress=False)
    assert res.sigma["E"] < 0.015 * 12000.0
    assert abs(res.values["E"] - 12000.0) < 3 * res.sigma["E"]
    assert abs(res.values["nu"] - 0.25) < 0.02
    assert 0.8 < res.reduced_chi2 < 1.2


@pytest.mark.slow
@pytest.mark.parametrize("friction_model", ["projected", "smooth"])
def test_tripod_friction_from_a_pushed_tilt_table_slide(friction_model):
    """μ from the tripod pushed at 100 mm/s down a 25° tilt (markers on the platform and feet)
    on either floor contact, data and fit on the same model: from half the true μ the fit
    lands within 2 % of it and within 3σ. The smooth contact's friction is regularised
    Coulomb, −μ fₙ v / √(|v|² + ε_v²), which at slips ≫ ε_v = 2 mm/s is μ fₙ: the same μ is
    identified. (The two models' slides differ in how the robot's feet take the load, so the
    data of one is not fitted with the other.)"""
    th = np.deg2rad(25.0)
    exp = sysid.generate("tripod", "dynamic", dict(friction=0.3), rows=40, seed=2,
                         commands=np.zeros((40, 9)),
                         gravity=(9810 * np.sin(th), 0.0, -9810 * np.cos(th)),
                         initial_velocity=(100.0, 0.0, 0.0), friction_model=friction_model)
    model = sysid.build_model(exp, dtype=jnp.float32)
    floor = model.scene.body.config.floor
    assert floor.friction_model == friction_model
    # the scene is that model's robot (its cable force limit)
    assert model.scene.body.config.max_cable_tension == sysid_scenes.robot_config(
        friction_model).max_cable_tension
    # the robot slides (μ is identifiable only while it does): ≥ 20 mm in 0.4 s
    slid = exp.markers[-1, :, 0].mean() - exp.markers[0, :, 0].mean()
    assert slid > 20.0
    res = sysid.fit(model, sysid.FitConfig(fit=("friction",), init=dict(friction=0.15),
                                           starts=1, max_iters=30), progress=False)
    assert res.values["friction"] == pytest.approx(0.3, rel=0.02)
    assert abs(res.values["friction"] - 0.3) < 3 * res.sigma["friction"] + 1e-4


@pytest.mark.slow
@pytest.mark.parametrize("optimizer", ["adam", "lbfgs"])
def test_optax_optimizers_reduce_the_loss(optimizer):
    """The optax alternatives to the default LM (reverse-mode gradients through the rollout).
    Slow tier: each compiles its own optimizer chunk (Adam 85 s of the default run's 936 s);
    the reverse-mode gradient they follow is checked against central differences in the
    default run (``test_loss_gradient_matches_central_differences``)."""
    exp = sysid.generate("leg", "static", dict(E=9000.0), rows=3, seed=0)
    model = sysid.build_model(exp, cg_iters=8)
    cfg = sysid.FitConfig(fit=("E",), init=dict(E=12000.0), starts=2, max_iters=4,
                          check_every=4, optimizer=optimizer, learning_rate=0.1)
    res = sysid.fit(model, cfg, progress=False)
    assert res.history.shape == (4, 2)
    assert res.loss < 0.5 * res.history[0, 0]
    assert abs(res.values["E"] - 9000.0) < abs(12000.0 - 9000.0)
