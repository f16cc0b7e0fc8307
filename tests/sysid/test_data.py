"""System identification data: files, lab data on their own clock, bad input."""

import dataclasses
import json

import numpy as np
import pytest

from tripod import sysid
from tripod.sysid.experiment_design import candidate_commands


def test_data_round_trip_npz_and_csv(static_exp, tmp_path):
    for name in ("d.npz", "d.csv"):
        path = sysid.save_experiment(static_exp, tmp_path / name)
        back = sysid.load_experiment(path)
        np.testing.assert_allclose(back.markers, static_exp.markers, atol=1e-5)
        np.testing.assert_allclose(back.commands, static_exp.commands, atol=1e-5)
        np.testing.assert_allclose(back.tensions, static_exp.tensions, atol=1e-5)
        assert back.cable_names == static_exp.cable_names and back.kind == "static"
        assert back.truth["E"] == pytest.approx(9000.0)
        assert back.friction_model == "projected"  # the scene default, also for old files
    # the tripod floor's friction model travels with the data
    smooth = dataclasses.replace(static_exp, friction_model="smooth")
    for name in ("s.npz", "s.csv"):
        assert sysid.load_experiment(sysid.save_experiment(smooth, tmp_path / name)
                                     ).friction_model == "smooth"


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
    with pytest.raises(sysid.DataError, match="friction_model must be one of"):
        sysid.Experiment(**{**_fields(e), "friction_model": "sticky"})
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
    return {f.name: getattr(e, f.name) for f in dataclasses.fields(e)}


@pytest.mark.compile_bound
def test_lab_files_round_trip_on_their_own_clock_frame_and_dropouts(tmp_path):
    """Tracks at 120 Hz in a camera frame, 15 ms behind the commands, 10 % samples missing,
    commands logged every other step: the simulation at the true parameters, frame and
    offset reproduces them to the noise (χ² ≈ 1); without the offset or the frame it does not."""
    _, cmds = candidate_commands("leg", "displacement", 40, 10, 15.0, seed=1)
    truth = dict(E=11000.0, nu=0.2)
    frame = dict(frame_rotation=(0.2, -0.1, 0.3), frame_translation=(40.0, -25.0, 800.0))
    setup = sysid.generate_lab(tmp_path / "lab", "leg", truth, commands=cmds, rows=40,
                               rate=120.0, rotation=frame["frame_rotation"],
                               translation=frame["frame_translation"], time_offset=0.015,
                               dropout=0.1, command_rate=50.0, seed=2)
    e = sysid.read_data(setup.parent)
    assert e.friction_model == "projected"
    other = json.loads(setup.read_text())
    other["friction_model"] = "smooth"
    (setup.parent / "setup-smooth.json").write_text(json.dumps(other))
    assert sysid.read_data(setup.parent / "setup-smooth.json").friction_model == "smooth"
    assert e.marker_times is not None and np.all(np.diff(e.marker_times) > 0)
    assert np.median(np.diff(e.marker_times)) == pytest.approx(1 / 120, rel=1e-3)
    assert 0.85 < e.n_valid / e.marker_valid.size < 0.95
    np.testing.assert_allclose(e.commands, cmds, atol=1e-4)  # held every other step
    model = sysid.build_model(e)
    vals = dict(sysid.nominal_values(model), **truth, **frame, time_shift=0.015)

    def chi2(v):
        r = np.asarray(sysid.residuals(model, v))
        return float(r @ r / (3 * e.n_valid))

    assert 0.8 < chi2(vals) < 1.2
    assert chi2(dict(vals, time_shift=0.0)) > 1.5
    assert chi2(dict(vals, frame_translation=(40.0, -25.0, 805.0))) > 10
    # the fit's starting frame, aligned to the motion simulated 2× off in E: near the truth
    w, t = sysid.model.initial_frame(model, dict(vals, E=22000.0))
    np.testing.assert_allclose(w, frame["frame_rotation"], atol=0.02)
    np.testing.assert_allclose(t, frame["frame_translation"], atol=5.0)


@pytest.mark.compile_bound
def test_lab_files_with_bad_content_are_rejected(tmp_path):
    _, cmds = candidate_commands("leg", "displacement", 10, 5, 10.0, seed=0)
    setup = sysid.generate_lab(tmp_path / "lab", "leg", {}, commands=cmds, rows=10)
    tracks = setup.parent / "tracks.csv"
    good = tracks.read_text()
    tracks.write_text(good.replace("m3,", "m99,", 1))
    with pytest.raises(sysid.DataError, match="m99"):
        sysid.read_data(setup)
    tracks.write_text(good.replace("time,marker", "t,marker", 1))
    with pytest.raises(sysid.DataError, match="header"):
        sysid.read_data(setup)
    tracks.write_text(good)
    log = setup.parent / "commands.csv"
    lines = log.read_text().splitlines()
    log.write_text("\n".join(lines[:1] + lines[2:]))  # the log starts after t = 0
    with pytest.raises(sysid.DataError, match="starts at"):
        sysid.read_data(setup)
    s = json.loads(setup.read_text())
    del s["markers"]
    setup.write_text(json.dumps(s))
    with pytest.raises(sysid.DataError, match="lacks.*markers"):
        sysid.read_data(setup)
    with pytest.raises(ValueError, match="time_shift needs marker_times"):
        exp = sysid.generate("leg", "dynamic", {}, rows=5)
        sysid.fit(sysid.build_model(exp), sysid.FitConfig(fit=("E", "time_shift")),
                  progress=False)
