"""System identification: data format, gradients, recovery of known parameters, bad input."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from tripod import sysid
from tripod.cli import sysid as cli


@pytest.fixture(scope="module")
def static_exp():
    # truth unknown to the fit; 0.5 mm marker noise, 2 N tension noise
    return sysid.generate("leg", "static", dict(E=9000.0, nu=0.22), rows=24, seed=3)


def test_data_round_trip_npz_and_csv(static_exp, tmp_path):
    for name in ("d.npz", "d.csv"):
        path = sysid.save_experiment(static_exp, tmp_path / name)
        back = sysid.load_experiment(path)
        np.testing.assert_allclose(back.markers, static_exp.markers, atol=1e-5)
        np.testing.assert_allclose(back.commands, static_exp.commands, atol=1e-5)
        np.testing.assert_allclose(back.tensions, static_exp.tensions, atol=1e-5)
        assert back.cable_names == static_exp.cable_names and back.kind == "static"
        assert back.truth["E"] == pytest.approx(9000.0)


def test_loss_gradient_matches_central_differences():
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
    g = np.asarray(jax.grad(loss)(p0))
    lf = jax.jit(loss)
    for i, h in enumerate([1.0, 1e-4, 1e-4, 1e-4, 1e-4]):
        e = jnp.zeros(5).at[i].set(h)
        fd = (float(lf(p0 + e)) - float(lf(p0 - e))) / (2 * h)
        assert g[i] == pytest.approx(fd, rel=1e-4, abs=1e-9 * abs(float(lf(p0))) / h)


def test_static_leg_fit_recovers_E_and_nu_from_3x_away(static_exp):
    model = sysid.build_model(static_exp)
    cfg = sysid.FitConfig(fit=("E", "nu"), init=dict(E=27000.0, nu=0.0822), starts=2,
                          max_iters=30)
    res = sysid.fit(model, cfg, progress=False)
    assert res.values["E"] == pytest.approx(9000.0, rel=0.02)
    assert abs(res.values["nu"] - 0.22) < 0.02
    # the Gauss–Newton 1σ is consistent with the error and the noise is recovered
    assert 0.5 < res.reduced_chi2 < 1.5
    assert abs(res.values["E"] - 9000.0) < 5 * res.sigma["E"]
    assert res.loss < 1e-3 * res.history[0].max()


def test_dynamic_leg_fit_without_tensions_recovers_E():
    """Dynamic data alone (markers only, no tensions) identifies E through the transient: the
    fit is consistent with the truth within 3σ and σ_E is about 1 % (with tensions it is
    0.03 %, see experiments/sysid/validation-cpu-2core.json)."""
    exp = sysid.generate("leg", "dynamic", dict(E=12000.0, nu=0.25), rows=200, seed=5,
                         with_tensions=False)
    model = sysid.build_model(exp)
    cfg = sysid.FitConfig(fit=("E", "nu"), init=dict(E=36000.0, nu=0.0822), starts=2,
                          max_iters=30)
    res = sysid.fit(model, cfg, progress=False)
    assert res.sigma["E"] < 0.015 * 12000.0
    assert abs(res.values["E"] - 12000.0) < 3 * res.sigma["E"]
    assert abs(res.values["nu"] - 0.25) < 0.02
    assert 0.8 < res.reduced_chi2 < 1.2


def test_bad_input_is_rejected_with_clear_errors(static_exp, tmp_path):
    e = static_exp
    with pytest.raises(sysid.DataError, match="markers must be"):
        sysid.Experiment(**{**_fields(e), "markers": e.markers[:-1]})
    bad = e.markers.copy()
    bad[3, 2, 1] = np.nan
    with pytest.raises(sysid.DataError, match="NaN"):
        sysid.Experiment(**{**_fields(e), "markers": bad})
    with pytest.raises(sysid.DataError, match="tensions must"):
        sysid.Experiment(**{**_fields(e), "tensions": e.tensions[:, :2]})
    # a CSV without a marker column
    path = sysid.save_experiment(e, tmp_path / "x.csv")
    lines = path.read_text().splitlines()
    header = lines[0].split(",")
    drop = header.index("m0_y")
    path.write_text("\n".join(",".join(v for j, v in enumerate(r.split(",")) if j != drop)
                              for r in lines))
    with pytest.raises(sysid.DataError, match="missing columns.*m0_y"):
        sysid.load_experiment(path)
    with pytest.raises(sysid.DataError, match="not found"):
        sysid.load_experiment(tmp_path / "nope.npz")
    (tmp_path / "junk.npz").write_bytes(b"not a zip")
    with pytest.raises(sysid.DataError, match="cannot read"):
        sysid.load_experiment(tmp_path / "junk.npz")
    # unknown cable, marker outside the body
    with pytest.raises(sysid.DataError, match="unknown cables"):
        sysid.build_model(sysid.Experiment(**{**_fields(e), "cable_names": ("c090", "c210",
                                                                           "cXXX")}))
    far = e.marker_rest.copy()
    far[0] = [0.0, 0.0, -300.0]
    with pytest.raises(sysid.DataError, match="outside the mesh"):
        sysid.build_model(sysid.Experiment(**{**_fields(e), "marker_rest": far}))
    # fit configuration: bounds violated, unknown names
    model = sysid.build_model(e)
    with pytest.raises(ValueError, match="violates its bounds"):
        sysid.fit(model, sysid.FitConfig(init=dict(E=5.0e6)), progress=False)
    with pytest.raises(ValueError, match="unknown parameters"):
        sysid.FitConfig(fit=("E", "stiffness"))
    with pytest.raises(ValueError, match="lower"):
        sysid.FitConfig(bounds=dict(E=(1e4, 1e3)))


def _fields(e):
    import dataclasses

    return {f.name: getattr(e, f.name) for f in dataclasses.fields(e)}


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


@pytest.mark.parametrize("optimizer", ["adam", "lbfgs"])
def test_optax_optimizers_reduce_the_loss(optimizer):
    """The optax alternatives to the default LM (reverse-mode gradients through the rollout)."""
    exp = sysid.generate("leg", "static", dict(E=9000.0), rows=3, seed=0)
    model = sysid.build_model(exp)
    cfg = sysid.FitConfig(fit=("E",), init=dict(E=12000.0), starts=2, max_iters=4,
                          check_every=4, optimizer=optimizer, learning_rate=0.1)
    res = sysid.fit(model, cfg, progress=False)
    assert res.history.shape == (4, 2)
    assert res.loss < 0.5 * res.history[0, 0]
    assert abs(res.values["E"] - 9000.0) < abs(12000.0 - 9000.0)
