"""``python -m tripod.sysid`` (``tripod-sysid``): system identification from measured data.

Two sub-commands::

    python -m tripod.sysid generate --scene leg --kind static --E 9000 --nu 0.2 --out data.npz
    python -m tripod.sysid fit data.npz --fit E nu --init E=30000 [--starts 4 --optimizer lm]

``generate`` simulates a synthetic experiment with known parameters and adds noise (the data
format is documented in :mod:`tripod.sysid.data` and the README). ``fit`` runs the
differentiable fit and writes a run folder ``runs/sysid-<time>/`` with

* ``fit.json`` — fitted values, 1σ (Gauss–Newton), loss, iterations, wall time, every start,
  and the truth when the data carries one (synthetic data) with the errors against it,
* ``params.json`` — the fitted parameters as a config the scenes, the env and the trainer load
  (:func:`tripod.fem.types.load_params`),
* ``config.json`` — the data file and every fit setting,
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
from tripod.cli.common import ArgumentParser, UsageError, add_common, guard, key_values
from tripod.fem.types import PARAM_NAMES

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


def plot_fit(run: Path, model, result, simulated) -> None:
    e = model.experiment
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

    mk, ten = (np.asarray(a) for a in simulated)
    ncol = 3 + (e.tensions is not None)
    fig, axes = plt.subplots(1, ncol, figsize=(4 * ncol, 3.6))
    xs = np.arange(e.n_rows) * (e.dt if e.kind == "dynamic" else 1)
    xlabel = "time (s)" if e.kind == "dynamic" else "equilibrium #"
    for d, name in enumerate("xyz"):
        ax = axes[d]
        for k in range(mk.shape[1]):
            ax.plot(xs, e.markers[:, k, d], ".", ms=3, color=f"C{k % 10}")
            ax.plot(xs, mk[:, k, d], "-", lw=1, color=f"C{k % 10}")
        ax.set_title(f"markers {name} (dots measured, lines fit)", fontsize=9)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("mm")
    if e.tensions is not None:
        ax = axes[3]
        for c in range(ten.shape[1]):
            ax.plot(xs, e.tensions[:, c] / 1000, ".", ms=3, color=f"C{c}")
            ax.plot(xs, ten[:, c] / 1000, "-", lw=1, color=f"C{c}", label=e.cable_names[c])
        ax.set_title("cable tensions", fontsize=9)
        ax.set_xlabel(xlabel)
        ax.set_ylabel("N")
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(run / "overlay.png", dpi=110)
    plt.close(fig)


def run_fit(data: str | Path, cfg, out: str | Path = "runs", progress: bool = True,
            name: str | None = None) -> Path:
    """Fit, write the run folder, return its path (library entry of ``fit``)."""
    exp = sysid.load_experiment(data)
    model = sysid.build_model(exp, cg_iters=cfg.cg_iters)
    run = Path(out) / (name or f"sysid-{time.strftime('%Y%m%d-%H%M%S')}")
    run.mkdir(parents=True, exist_ok=True)
    (run / "config.json").write_text(json.dumps(
        {"data": str(data), "fit": dataclasses.asdict(cfg), "experiment": {
            k: v for k, v in exp.meta().items() if k != "marker_rest"}}, indent=1, default=str))
    result = sysid.fit(model, cfg, progress=progress)
    summary = result.summary()
    if exp.truth:
        err = {}
        for k in cfg.fit:
            fv, tv = np.asarray(result.values[k]), np.asarray(exp.truth[k])
            err[k] = dict(abs=np.abs(fv - tv).tolist(),
                          rel=(np.abs(fv - tv) / np.maximum(np.abs(tv), 1e-12)).tolist())
        summary["truth"] = {k: exp.truth[k] for k in cfg.fit}
        summary["error"] = err
    summary["device"] = str(jax.devices()[0].device_kind)
    (run / "fit.json").write_text(json.dumps(summary, indent=1))
    (run / "params.json").write_text(json.dumps(sysid.params_config(result.values), indent=1))
    simulated = jax.jit(lambda: sysid.simulate(model, result.values))()
    plot_fit(run, model, result, simulated)
    return run


def parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description=__doc__)
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="simulate a synthetic experiment with known parameters")
    g.add_argument("--scene", default="leg", choices=sysid.SCENES)
    g.add_argument("--mesh", default=None)
    g.add_argument("--kind", default="static", choices=sysid.KINDS)
    g.add_argument("--rows", type=int, default=24, help="equilibria (static) or steps (dynamic)")
    g.add_argument("--cable-mode", default="displacement", choices=list(sysid.CABLE_MODES))
    for k in PARAM_NAMES:
        g.add_argument(f"--{k}", type=float, default=None, help=f"true {k} (default nominal)")
    g.add_argument("--noise", type=float, default=0.5, help="marker noise (mm)")
    g.add_argument("--tension-noise", type=float, default=2000.0, help="tension noise (mN)")
    g.add_argument("--no-tensions", action="store_true", help="do not record tensions")
    g.add_argument("--tilt", type=float, default=0.0,
                   help="tilt of gravity toward +x (deg): a tilt-table sliding experiment")
    add_common(g, out=None, seed=0, progress=False, out_help="output file (.npz or .csv + .json)")

    f = sub.add_parser("fit", help="fit parameters to a data file")
    f.add_argument("data")
    f.add_argument("--fit", nargs="+", default=["E", "nu"], help=f"of {list(sysid.PARAM_SPACE)}")
    f.add_argument("--init", nargs="*", help="NAME=VALUE initial values")
    f.add_argument("--fixed", nargs="*", help="NAME=VALUE held values")
    f.add_argument("--bounds", nargs="*", help="NAME=LO,HI")
    f.add_argument("--starts", type=int, default=4)
    f.add_argument("--optimizer", default="lm", choices=list(sysid.OPTIMIZERS))
    f.add_argument("--lr", type=float, default=0.05, help="Adam learning rate")
    f.add_argument("--max-iters", type=int, default=200)
    f.add_argument("--rtol", type=float, default=1e-4)
    f.add_argument("--marker-weight", type=float, default=1.0)
    f.add_argument("--tension-weight", type=float, default=1.0)
    f.add_argument("--cg-iters", type=int, default=8)
    add_common(f, out="runs", seed=0, out_help="parent of the run folder (default runs)")
    return p


def run(argv=None):
    """Generate a data file or fit one; returns its path or the fit's run folder."""
    p = parser()
    a = p.parse_args(argv)

    if a.cmd == "generate":
        if not a.out:
            p.error("generate needs --out FILE (.npz, or .csv with a .json beside it)")
        truth = {k: getattr(a, k) for k in PARAM_NAMES
                 if getattr(a, k) is not None}
        th = np.deg2rad(a.tilt)
        exp = sysid.generate(a.scene, a.kind, truth, rows=a.rows, noise=a.noise,
                             tension_noise=a.tension_noise, seed=a.seed, mesh=a.mesh,
                             cable_mode=a.cable_mode, with_tensions=not a.no_tensions,
                             gravity=(9810.0 * np.sin(th), 0.0, -9810.0 * np.cos(th)))
        path = sysid.save_experiment(exp, a.out)
        print(f"wrote {path} ({exp.n_rows} rows, {exp.marker_rest.shape[0]} markers)")
        return path
    try:
        cfg = sysid.FitConfig(fit=tuple(a.fit), init=_kv(a.init, "--init"),
                              fixed=_kv(a.fixed, "--fixed"), bounds=_bounds(a.bounds),
                              starts=a.starts, optimizer=a.optimizer, learning_rate=a.lr,
                              max_iters=a.max_iters, rtol=a.rtol,
                              marker_weight=a.marker_weight, tension_weight=a.tension_weight,
                              cg_iters=a.cg_iters, seed=a.seed)
    except ValueError as err:
        p.error(str(err))
    run_dir = run_fit(a.data, cfg, a.out, progress=not a.no_progress)
    s = json.loads((run_dir / "fit.json").read_text())
    for k in cfg.fit:
        line = f"{k:>9} = {s['values'][k]}  ± {s['sigma'][k]}"
        if "truth" in s:
            line += f"   (truth {s['truth'][k]})"
        print(line)
    print(f"loss {s['loss']:.4g}, {s['iterations']} iterations, {s['seconds']} s → {run_dir}")
    return run_dir


main = guard(PROG)(run)
