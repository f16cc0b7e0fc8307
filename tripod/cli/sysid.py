"""``python -m tripod.sysid`` (``tripod-sysid``): system identification from measured data.

Three sub-commands, the lab workflow in order::

    python -m tripod.sysid design --scene leg --fit E nu --budget 4 [--modes displacement force]
    python -m tripod.sysid generate --E 9000 --nu 0.2 --out data.npz      # a designed experiment
    python -m tripod.sysid fit data.npz [more.npz lab/setup.json] --fit E nu --init E=30000

``design`` proposes the excitation that best identifies the chosen parameters from the markers
(:mod:`tripod.sysid.experiment_design`) and prints each one's expected 1σ before any data is
taken; it writes the plan (``--out plan.json``). ``generate`` simulates an experiment with known
parameters and adds noise: by default the designed one (``--design plan.json`` reuses a plan;
``--kind static|dynamic`` the random commands of earlier versions); an ``--out`` without a
``.npz``/``.csv`` suffix writes lab files (motion-capture tracks on their own clock, see
:mod:`tripod.sysid.lab`). ``fit`` runs the differentiable fit on one experiment or several at
once (shared parameters, per-experiment nuisance) and writes a run folder
``runs/sysid-<time>/`` with

* ``fit.json`` — fitted values, 1σ (Gauss–Newton), loss, iterations, wall time, every start,
  and the truth when the data carries one (synthetic data) with the errors against it,
* ``params.json`` — the fitted parameters as a config the scenes, the env and the trainer load
  (:func:`tripod.fem.types.load_params`),
* ``config.json`` — the data files and every fit setting,
* ``loss_curve.png`` — loss per iteration for every start,
* ``overlay.png`` — measured vs simulated markers (and tensions) at the fitted values.
"""

from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import jax
import matplotlib.pyplot as plt
import numpy as np

from tripod import sysid
from tripod.cli.common import (
    ArgumentParser,
    UsageError,
    add_common,
    guard,
    key_values,
    read_json,
)
from tripod.fem.contact import FRICTION_MODELS
from tripod.fem.types import PARAM_NAMES, Params

PROG = "python -m tripod.sysid"


def _numbers(v: str):
    vals = [float(x) for x in v.split(",")]
    return vals if len(vals) > 1 else vals[0]


def _kv(items, what: str) -> dict:
    return key_values(items, what, _numbers)


def _bounds(items) -> dict:
    out = {}
    for k, v in _kv(items, "--bounds").items():
        if not isinstance(v, list) or len(v) != 2:
            raise UsageError(f"--bounds {k}: expected NAME=LO,HI")
        out[k] = tuple(v)
    return out


def plot_fit(run: Path, models, result, simulated) -> None:
    fig, ax = plt.subplots(figsize=(6, 4))
    h = np.asarray(result.history)
    for j in range(h.shape[1]):
        ax.semilogy(np.arange(1, len(h) + 1), h[:, j], label=f"start {j}")
    ax.set_xlabel("iteration")
    ax.set_ylabel("loss  ½ mean(r²)")
    ax.legend(fontsize=7)
    ax.set_title("sysid loss")
    fig.tight_layout()
    fig.savefig(run / "loss_curve.png", dpi=110)
    plt.close(fig)

    ncol = 3 + any(m.experiment.tensions is not None for m in models)
    fig, axes = plt.subplots(len(models), ncol, figsize=(4 * ncol, 3.6 * len(models)),
                             squeeze=False)
    for row, (model, (mk, ten)) in enumerate(zip(models, simulated, strict=True)):
        e = model.experiment
        mk, ten = np.asarray(mk), np.asarray(ten)
        valid = np.ones(mk.shape[:2], bool) if e.marker_valid is None else e.marker_valid
        if e.marker_times is not None:
            xs = np.asarray(e.marker_times)
        else:
            xs = np.arange(e.n_rows) * (e.dt if e.kind == "dynamic" else 1)
        xlabel = "time (s)" if e.kind == "dynamic" else "equilibrium #"
        for d, name in enumerate("xyz"):
            ax = axes[row, d]
            for k in range(mk.shape[1]):
                ok = valid[:, k]
                ax.plot(xs[ok], e.markers[ok, k, d], ".", ms=3, color=f"C{k % 10}")
                ax.plot(xs, mk[:, k, d], "-", lw=1, color=f"C{k % 10}")
            ax.set_title(f"experiment {row}: markers {name} (dots measured, lines fit)",
                         fontsize=8)
            ax.set_xlabel(xlabel)
            ax.set_ylabel("mm")
        if e.tensions is not None:
            ax = axes[row, 3]
            ts = np.arange(e.n_rows) * (e.dt if e.kind == "dynamic" else 1)
            for c in range(ten.shape[1]):
                ax.plot(ts, e.tensions[:, c] / 1000, ".", ms=3, color=f"C{c}")
                ax.plot(ts, ten[:, c] / 1000, "-", lw=1, color=f"C{c}", label=e.cable_names[c])
            ax.set_title("cable tensions", fontsize=9)
            ax.set_xlabel(xlabel)
            ax.set_ylabel("N")
            ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(run / "overlay.png", dpi=110)
    plt.close(fig)


def _truth_errors(exps, cfg, values) -> tuple[dict, dict]:
    """Truth and error of each fitted parameter (nuisance ones per experiment) where the data
    carries its truth."""
    truth, err = {}, {}
    for k in cfg.fit:
        if k in sysid.NUISANCE and len(exps) > 1:
            tv = [None if not e.truth or k not in e.truth else e.truth[k] for e in exps]
            if any(t is None for t in tv):
                continue
            fv = values[k]
        else:
            if not exps[0].truth or k not in exps[0].truth:
                continue
            tv, fv = exps[0].truth[k], values[k]
        tv, fv = np.asarray(tv, float), np.asarray(fv, float)
        truth[k] = tv.tolist()
        err[k] = dict(abs=np.abs(fv - tv).tolist(),
                      rel=(np.abs(fv - tv) / np.maximum(np.abs(tv), 1e-12)).tolist())
    return truth, err


def run_fit(data, cfg, out: str | Path = "runs", progress: bool = True,
            name: str | None = None) -> Path:
    """Fit one data file or several together, write the run folder, return its path (library
    entry of ``fit``)."""
    paths = [data] if isinstance(data, str | Path) else list(data)
    exps = [sysid.read_data(d) for d in paths]
    models = [sysid.build_model(e, cg_iters=cfg.cg_iters) for e in exps]
    run = Path(out) / (name or f"sysid-{time.strftime('%Y%m%d-%H%M%S')}")
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps(
        {"data": [str(d) for d in paths], "fit": dataclasses.asdict(cfg), "experiments": [
            {k: v for k, v in e.meta().items() if k != "marker_rest"} for e in exps]},
        indent=1, default=str))
    result = sysid.fit(models, cfg, progress=progress)
    summary = result.summary()
    truth, err = _truth_errors(exps, cfg, result.values)
    if truth:
        summary["truth"] = truth
        summary["error"] = err
    summary["device"] = str(jax.devices()[0].device_kind)
    (run / "fit.json").write_text(json.dumps(summary, indent=1))
    physical = {k: v for k, v in result.values.items() if k not in sysid.NUISANCE}
    (run / "params.json").write_text(json.dumps(sysid.params_config(physical), indent=1))
    per = _per_experiment(result.values, len(models))
    simulated = [sysid.compile_fn(lambda m=m, v=v: sysid.simulate(m, v))()
                 for m, v in zip(models, per, strict=True)]
    plot_fit(run, models, result, simulated)
    return run


def _per_experiment(values: dict, n: int) -> list[dict]:
    if n == 1:
        return [values]
    return [{k: (v[j] if k in sysid.NUISANCE else v) for k, v in values.items()}
            for j in range(n)]


def _markers(spec: str | None, scene: str):
    """``--markers``: ``default`` (the scene's), ``tip`` (the leg tip or the platform centre
    alone) or a JSON file (a list of [x, y, z] or {name: [x, y, z]}, mm)."""
    if spec in (None, "default"):
        return None
    if spec == "tip":
        return sysid.default_markers(scene)[:1]
    d = read_json(spec, "marker file")
    pts = np.asarray(list(d.values()) if isinstance(d, dict) else d, float)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) == 0:
        raise UsageError(f"--markers {spec}: expected a list of [x, y, z] positions")
    return pts


def _design_args(g, fit_default=True) -> None:
    if fit_default:
        g.add_argument("--fit", nargs="+", default=["E", "nu"],
                       help="parameters to design for (default E nu)")
    g.add_argument("--budget", type=float, default=4.0,
                   help="experiment duration (s); 4 s identified E to 2 %% and ν to 0.02 in 10 of "
                        "10 random materials from markers only, 2 s in 8")
    g.add_argument("--modes", nargs="+", default=["displacement"],
                   choices=list(sysid.CABLE_MODES), help="cable modes the rig has")
    g.add_argument("--tilts", nargs="+", type=float, default=[0.0],
                   help="gravity tilts (deg, toward +x) a tilt table can set")
    g.add_argument("--nuisance", nargs="*", default=[], choices=list(sysid.NUISANCE),
                   help="nuisance parameters the fit will estimate too")
    g.add_argument("--guess", nargs="*", help="NAME=VALUE: parameters to design at")
    g.add_argument("--markers", default=None,
                   help="default | tip | JSON file of marker rest positions (mm)")


def _run_design(a, scene, mesh, noise) -> sysid.Design:
    return sysid.design(scene, tuple(a.fit), mesh=mesh, markers=_markers(a.markers, scene),
                        budget=a.budget, noise=noise, modes=tuple(a.modes),
                        tilts=tuple(a.tilts), nuisance=tuple(a.nuisance),
                        guess=_kv(a.guess, "--guess"), seed=a.seed)


def _print_design(d: sysid.Design) -> None:
    print(f"designed experiment: {d.seconds:g} s, {d.cable_mode} cables, tilt {d.tilt_deg:g}°,"
          f" levels held {d.candidates[0]['segment']} steps, full scale "
          f"{d.candidates[0]['amplitude']:g}")
    for k in d.fit:
        rel = f" ({100 * d.sigma[k] / abs(d.guess[k]):.2g} %)" if sysid.PARAM_SPACE[k][0] == \
            "log" else ""
        print(f"  expected 1σ {k:>8} = {d.sigma[k]:.4g}{rel}")
    worst = d.candidates[-1]
    print(f"  ({len(d.candidates)} candidates; the worst: " + ", ".join(
        f"σ_{k} {worst['sigma'][k]:.3g}" for k in d.fit) + ")")


def parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    d = sub.add_parser("design", help="design the experiment that identifies the parameters")
    d.add_argument("--scene", default="leg", choices=sysid.SCENES)
    d.add_argument("--mesh", default=None)
    d.add_argument("--noise", type=float, default=0.5, help="marker noise (mm)")
    _design_args(d)
    add_common(d, out=None, seed=0, progress=False, out_help="write the plan (.json)")

    g = sub.add_parser("generate", help="simulate an experiment with known parameters")
    g.add_argument("--scene", default="leg", choices=sysid.SCENES)
    g.add_argument("--mesh", default=None)
    g.add_argument("--kind", default="designed", choices=("designed", *sysid.KINDS),
                   help="designed (default): the designed experiment; static / dynamic: "
                        "random commands")
    g.add_argument("--design", default=None, help="a plan written by `design --out`")
    g.add_argument("--rows", type=int, default=24,
                   help="equilibria (static) or steps (dynamic) of random commands")
    g.add_argument("--cable-mode", default="displacement", choices=list(sysid.CABLE_MODES),
                   help="of random commands")
    for k in PARAM_NAMES:
        g.add_argument(f"--{k}", type=float, default=None, help=f"true {k} (default nominal)")
    g.add_argument("--noise", type=float, default=0.5, help="marker noise (mm)")
    g.add_argument("--tension-noise", type=float, default=2000.0, help="tension noise (mN)")
    g.add_argument("--no-tensions", action="store_true", help="do not record tensions")
    g.add_argument("--friction-model", default="projected", choices=list(FRICTION_MODELS),
                   help="the tripod floor's friction model (default projected)")
    g.add_argument("--tilt", type=float, default=0.0,
                   help="tilt of gravity toward +x (deg) of random commands")
    _design_args(g)
    lab = g.add_argument_group("lab files (an --out without .npz/.csv)")
    lab.add_argument("--rate", type=float, default=120.0, help="camera frame rate (Hz)")
    lab.add_argument("--camera-rotation", default="0,0,0", help="rx,ry,rz rotation vector (rad)")
    lab.add_argument("--camera-translation", default="0,0,0", help="x,y,z (mm)")
    lab.add_argument("--time-offset", type=float, default=0.0, help="marker clock offset (s)")
    lab.add_argument("--dropout", type=float, default=0.0, help="fraction of missing samples")
    lab.add_argument("--marker-error", type=float, default=None,
                     help="1σ of random marker placement errors (mm; fit them as "
                          "marker_offsets)")
    add_common(g, out=None, seed=0, progress=False,
               out_help="output file (.npz, or .csv + .json) or lab folder")

    f = sub.add_parser("fit", help="fit parameters to one or several data files")
    f.add_argument("data", nargs="+", help=".npz / .csv data, lab setup .json or lab folder")
    f.add_argument("--fit", nargs="+", default=["E", "nu"], help=f"of {list(sysid.PARAM_SPACE)}")
    f.add_argument("--init", nargs="*", help="NAME=VALUE initial values")
    f.add_argument("--fixed", nargs="*", help="NAME=VALUE held values")
    f.add_argument("--bounds", nargs="*", help="NAME=LO,HI")
    f.add_argument("--starts", type=int, default=4)
    f.add_argument("--optimizer", default="lm", choices=list(sysid.OPTIMIZERS))
    f.add_argument("--lr", type=float, default=0.05, help="Adam learning rate")
    f.add_argument("--max-iters", type=int, default=200)
    f.add_argument("--rtol", type=float, default=1e-6)
    f.add_argument("--chi2-tol", type=float, default=0.1,
                   help="stop when χ² falls by less than this over a check (default 0.1)")
    f.add_argument("--marker-weight", type=float, default=1.0)
    f.add_argument("--tension-weight", type=float, default=1.0)
    f.add_argument("--cg-iters", type=int, default=16)
    add_common(f, out="runs", seed=0, out_help="parent of the run folder (default runs)")
    return p


def _vector(v: str, flag: str) -> tuple:
    try:
        x = tuple(float(c) for c in v.split(","))
    except ValueError:
        raise UsageError(f"{flag}: expected three numbers x,y,z, got {v!r}") from None
    if len(x) != 3:
        raise UsageError(f"{flag}: expected three numbers x,y,z, got {v!r}")
    return x


def _generate(p, a):
    if not a.out:
        p.error("generate needs --out FILE (.npz, or .csv with a .json beside it) or a folder")
    truth = {k: getattr(a, k) for k in PARAM_NAMES if getattr(a, k) is not None}
    Params.create(**truth)  # names a bad value before anything is simulated
    kw = dict(noise=a.noise, seed=a.seed, mesh=a.mesh, friction_model=a.friction_model)
    if a.design or a.kind == "designed":
        plan = sysid.load_design(a.design) if a.design else _run_design(a, a.scene, a.mesh,
                                                                         a.noise)
        _print_design(plan)
        kw.update(scene=plan.scene, mesh=plan.mesh, commands=plan.commands,
                  rows=len(plan.commands), cable_mode=plan.cable_mode, gravity=plan.gravity,
                  markers=plan.marker_rest, dt=plan.dt)
        kind = "dynamic"
    else:
        kw.update(scene=a.scene, rows=a.rows, cable_mode=a.cable_mode,
                  gravity=sysid.tilt_gravity(a.tilt))
        kind = a.kind
    out = Path(a.out)
    if out.suffix in (".npz", ".csv"):
        exp = sysid.generate(kind=kind, truth=truth, tension_noise=a.tension_noise,
                             with_tensions=not a.no_tensions, **kw)
        path = sysid.save_experiment(exp, out)
        print(f"wrote {path} ({exp.n_rows} rows, {exp.marker_rest.shape[0]} markers)")
        return path
    if kind != "dynamic":
        p.error("lab files hold dynamic experiments (use --kind designed or dynamic)")
    if not 0 <= a.dropout < 1:
        p.error(f"--dropout must be in [0, 1), got {a.dropout}")
    if not a.rate > 0:
        p.error(f"--rate must be positive, got {a.rate}")
    if a.marker_error is not None and not a.marker_error >= 0:
        p.error(f"--marker-error must be >= 0, got {a.marker_error}")
    scene = kw.pop("scene")
    path = sysid.generate_lab(out, scene, truth, rate=a.rate,
                              rotation=_vector(a.camera_rotation, "--camera-rotation"),
                              translation=_vector(a.camera_translation, "--camera-translation"),
                              time_offset=a.time_offset, dropout=a.dropout,
                              marker_error=a.marker_error, **kw)
    print(f"wrote lab files {path.parent} (setup.json, tracks.csv, commands.csv)")
    return path


def run(argv=None):
    """Design, generate or fit; returns the plan, the data path or the fit's run folder."""
    p = parser()
    a = p.parse_args(argv)

    if a.cmd == "design":
        plan = _run_design(a, a.scene, a.mesh, a.noise)
        _print_design(plan)
        if a.out:
            print(f"wrote {plan.save(a.out)}")
        return plan
    if a.cmd == "generate":
        return _generate(p, a)
    try:
        cfg = sysid.FitConfig(fit=tuple(a.fit), init=_kv(a.init, "--init"),
                              fixed=_kv(a.fixed, "--fixed"), bounds=_bounds(a.bounds),
                              starts=a.starts, optimizer=a.optimizer, learning_rate=a.lr,
                              max_iters=a.max_iters, rtol=a.rtol, chi2_tol=a.chi2_tol,
                              marker_weight=a.marker_weight, tension_weight=a.tension_weight,
                              cg_iters=a.cg_iters, seed=a.seed)
    except ValueError as err:
        p.error(str(err))
    run_dir = run_fit(a.data, cfg, a.out, progress=not a.no_progress)
    s = json.loads((run_dir / "fit.json").read_text())
    for k in cfg.fit:
        line = f"{k:>9} = {s['values'][k]}  ± {s['sigma'][k]}"
        if "truth" in s and k in s["truth"]:
            line += f"   (truth {s['truth'][k]})"
        print(line)
    print(f"loss {s['loss']:.4g}, χ²/dof {s['reduced_chi2']:.3g}, {s['iterations']} iterations, "
          f"{s['seconds']} s → {run_dir}")
    if not s["converged"]:
        print(f"warning: not converged (a Gauss–Newton step would still lower χ² by "
              f"{s['gn_gain']:.3g}); raise --max-iters or check the starting values")
    return run_dir


main = guard(PROG)(run)
