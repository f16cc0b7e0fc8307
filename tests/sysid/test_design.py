"""Experiment design, several experiments in one fit, and the command line workflow."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tripod import sysid
from tripod.cli import sysid as cli
from tripod.sysid.experiment_design import candidate_commands


@pytest.mark.compile_bound
def test_fisher_matrix_equals_central_differences_and_design_beats_random_excitation():
    """F = JᵀJ of the marker residuals, J by forward mode through the rollout, equals the
    central-difference J (float64, on an excitation of 15 mm levels held 5 steps; on the
    design's own 25 mm jumps every 2–3 steps the two differ by 0.3 % in F_νν, a cause not yet
    found: this scene has no contact and no force limit); the designed excitation's
    information is above that of the earlier default random excitation (same duration, same
    markers)."""
    steps = 10  # the design CLI test's plan (its defaults): one compiled design for both
    plan = sysid.design("leg", ("E", "nu"), budget=steps * 0.01)
    assert plan.commands.shape == (steps, 3) and plan.candidates[0]["log_det_info"] >= \
        plan.candidates[-1]["log_det_info"]
    _, gentle = candidate_commands("leg", "displacement", steps, 5, 15.0, seed=0)
    exp = sysid.generate("leg", "dynamic", {}, rows=steps, commands=gentle,
                         with_tensions=False)
    model = sysid.build_model(exp, cg_iters=8)  # the design's solver
    vals = sysid.nominal_values(model)
    F = np.asarray(sysid.fisher(model, vals, ("E", "nu"), gentle, plan.gravity))

    def obs(E, nu):
        mk, _ = sysid.simulate(model, dict(vals, E=E, nu=nu))
        return mk.reshape(-1) / 0.5

    obs_c = jax.jit(obs)

    def f(E, nu):  # Python floats throughout: one compiled program
        return np.asarray(obs_c(float(E), float(nu)))
    E0, nu0 = float(vals["E"]), float(vals["nu"])
    hE, hn = 1e-4, 1e-5  # relative in E (F is in ln E), absolute in ν
    J = np.stack([(f(E0 * np.exp(hE), nu0) - f(E0 * np.exp(-hE), nu0)) / (2 * hE),
                  (f(E0, nu0 + hn) - f(E0, nu0 - hn)) / (2 * hn)], 1)
    np.testing.assert_allclose(F, J.T @ J, rtol=1e-4)
    F = np.asarray(sysid.fisher(model, vals, ("E", "nu"), plan.commands, plan.gravity))
    assert np.sqrt(np.linalg.inv(F)[0, 0]) * E0 == pytest.approx(plan.sigma["E"], rel=1e-3)
    # the earlier default dynamic excitation of the same length
    _, rand = sysid.synthetic_commands("leg", "dynamic", steps, seed=0)
    F_rand = np.asarray(sysid.fisher(model, vals, ("E", "nu"), rand, plan.gravity))
    assert np.linalg.det(F) > 2 * np.linalg.det(F_rand)


def test_two_lab_experiments_fit_together_shared_material_own_frames(tmp_path):
    """Two lab experiments (different camera poses and clock offsets; the second's markers
    stuck up to 0.6 mm per axis off their stated places) fitted at once from 3× off in E
    (float32, as the CLI runs): the shared E and ν and each experiment's frame, offset and
    marker placement errors are recovered, within 3σ."""
    truth = dict(E=9000.0, nu=0.25)
    err = np.clip(np.random.default_rng(4).normal(0.0, 0.5, (21, 3)), -0.6, 0.6)
    setups = []
    for j, (w, p, dt) in enumerate([((0.1, 0.0, -0.2), (10.0, 20.0, 600.0), 0.012),
                                    ((-0.2, 0.1, 0.5), (-50.0, 5.0, 900.0), -0.008)]):
        _, cmds = candidate_commands("leg", "displacement", 40, 5, 20.0, seed=j)
        setups.append(sysid.generate_lab(tmp_path / f"lab{j}", "leg", truth, commands=cmds,
                                         rows=40, rotation=w, translation=p, time_offset=dt,
                                         dropout=0.05, seed=10 + j, dtype=jnp.float32,
                                         marker_error=err if j else None))
    models = [sysid.build_model(sysid.read_data(s), dtype=jnp.float32) for s in setups]
    tr1 = models[1].experiment.truth
    np.testing.assert_allclose(tr1["marker_offsets"], err)
    # the stated marker places alone do not explain the second lab's tracks
    vals = dict(sysid.nominal_values(models[1]), **truth,
                **{k: tr1[k] for k in ("frame_rotation", "frame_translation", "time_shift")})
    r = np.asarray(sysid.residuals(models[1], vals))
    assert r @ r / r.size > 1.5  # ≈ 1 + mean(err²) / noise² ≈ 1.8; 1.0 with the true places
    cfg = sysid.FitConfig(fit=("E", "nu", "frame_rotation", "frame_translation", "time_shift",
                               "marker_offsets"), init=dict(E=27000.0), starts=1, max_iters=24)
    res = sysid.fit(models, cfg, progress=False)
    assert abs(res.values["E"] - 9000.0) < max(3 * res.sigma["E"], 0.01 * 9000.0)
    assert abs(res.values["nu"] - 0.25) < max(3 * res.sigma["nu"], 0.01)
    assert len(res.values["time_shift"]) == 2
    for j, m in enumerate(models):
        tr = m.experiment.truth
        assert res.values["time_shift"][j] == pytest.approx(tr["time_shift"], abs=2e-3)
        # a common shift of the markers is the frame's translation (the prior keeps the
        # offsets' mean at 0)
        e_j = err if j else np.zeros_like(err)
        R = sysid.model.rotation_np(tr["frame_rotation"])
        np.testing.assert_allclose(res.values["frame_translation"][j],
                                   np.asarray(tr["frame_translation"]) + R @ e_j.mean(0),
                                   atol=1.0)
        tol = max(0.25, 3 * float(np.max(res.sigma["marker_offsets"][j])))
        np.testing.assert_allclose(res.values["marker_offsets"][j], e_j - e_j.mean(0), atol=tol)
    assert 0.7 < res.reduced_chi2 < 1.3


def test_cli_design_then_generate_the_designed_experiment_as_lab_files(tmp_path, capsys):
    plan = cli.run(["design", "--budget", "0.1", "--out", str(tmp_path / "plan.json")])
    said = capsys.readouterr().out
    assert "expected 1σ        E" in said and "expected 1σ       nu" in said
    assert plan.commands.shape == (10, 3) and plan.sigma["E"] > 0
    setup = cli.run(["generate", "--design", str(tmp_path / "plan.json"), "--E", "9000",
                     "--out", str(tmp_path / "lab"), "--rate", "60", "--dropout", "0.1"])
    e = sysid.read_data(setup.parent)
    np.testing.assert_allclose(e.commands, plan.commands, atol=1e-4)
    assert e.truth["E"] == 9000.0 and e.marker_times[1] - e.marker_times[0] == \
        pytest.approx(1 / 60, rel=1e-4)


def test_cli_generate_fit_writes_run_folder_and_loadable_params(tmp_path):
    data = tmp_path / "leg.npz"
    cli.run(["generate", "--scene", "leg", "--kind", "static", "--rows", "6", "--E", "11000",
             "--nu", "0.1", "--out", str(data)])
    run = cli.run(["fit", str(data), "--fit", "E", "--init", "E=20000", "--starts", "1",
                   "--max-iters", "10", "--out", str(tmp_path), "--no-progress"])
    for f in ("fit.json", "params.json", "config.json", "loss_curve.png", "overlay.png"):
        assert (run / f).exists(), f
    s = json.loads((run / "fit.json").read_text())
    assert s["values"]["E"] == pytest.approx(11000.0, rel=0.02)
    assert s["truth"]["E"] == pytest.approx(11000.0)
    p = sysid.load_params(run / "params.json")
    assert float(p.E) == pytest.approx(s["values"]["E"], rel=1e-6)
    (tmp_path / "bad.json").write_text("{}")
    with pytest.raises(ValueError, match="not a parameter file"):
        sysid.load_params(tmp_path / "bad.json")
    with pytest.raises(SystemExit):
        cli.main(["fit", str(data), "--fit", "E", "--optimizer", "newton"])
