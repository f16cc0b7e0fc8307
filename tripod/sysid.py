"""System identification from measured data (``python -m tripod.sysid``).

Two sub-commands::

    python -m tripod.sysid generate --scene leg --kind static --E 9000 --nu 0.2 --out data.npz
    python -m tripod.sysid fit data.npz --fit E nu --init E=30000 [--starts 4 --optimizer lm]

``generate`` simulates a synthetic experiment with known parameters and adds noise (the data
format is documented in :mod:`tripod.train.sysid` and the README). ``fit`` runs the
differentiable fit and writes a run folder ``runs/sysid-<time>/`` with

* ``fit.json`` — fitted values, 1σ (Gauss–Newton), loss, iterations, wall time, every start,
  and the truth when the data carries one (synthetic data) with the errors against it,
* ``params.json`` — the fitted parameters as a config the scenes, the env and the trainer load
  (``tripod.train.sysid.load_params``),
* ``config.json`` — the data file and every fit setting,
* ``loss_curve.png`` — loss per iteration for every start,
* ``overlay.png`` — measured vs simulated markers (and tensions) at the fitted values.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np


def _kv(items, what: str) -> dict:
    out = {}
    for it in items or []:
        if "=" not in it:
            raise SystemExit(f"{what}: expected NAME=VALUE, got {it!r}")
        k, v = it.split("=", 1)
        vals = [float(x) for x in v.split(",")]
        out[k] = vals if len(vals) > 1 else vals[0]
    return out


def _bounds(items) -> dict:
    out = {}
    for k, v in _kv(items, "--bounds").items():
        if not isinstance(v, list) or len(v) != 2:
            raise SystemExit(f"--bounds {k}: expected NAME=LO,HI")
        out[k] = tuple(v)
    return out


def plot_fit(run: Path, model, result, simulated) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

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
    import jax

    from tripod.train import sysid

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


def main(argv=None):
    from tripod.train import sysid

    p = argparse.ArgumentParser(prog="python -m tripod.sysid", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="cmd", required=True)
    g = sub.add_parser("generate", help="simulate a synthetic experiment with known parameters")
    g.add_argument("--scene", default="leg", choices=sysid.SCENES)
    g.add_argument("--mesh", default=None)
    g.add_argument("--kind", default="static", choices=sysid.KINDS)
    g.add_argument("--rows", type=int, default=24, help="equilibria (static) or steps (dynamic)")
    g.add_argument("--cable-mode", default="displacement", choices=list(sysid.CABLE_MODES))
    for k in ("E", "nu", "mass", "alpha", "beta", "friction"):
        g.add_argument(f"--{k}", type=float, default=None, help=f"true {k} (default nominal)")
    g.add_argument("--noise", type=float, default=0.5, help="marker noise (mm)")
    g.add_argument("--tension-noise", type=float, default=2000.0, help="tension noise (mN)")
    g.add_argument("--no-tensions", action="store_true", help="do not record tensions")
    g.add_argument("--tilt", type=float, default=0.0,
                   help="tilt of gravity toward +x (deg): a tilt-table sliding experiment")
    g.add_argument("--seed", type=int, default=0)
    g.add_argument("--out", required=True, help="output file (.npz or .csv + .json)")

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
    f.add_argument("--seed", type=int, default=0)
    f.add_argument("--out", default="runs")
    f.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)

    if a.cmd == "generate":
        truth = {k: getattr(a, k) for k in ("E", "nu", "mass", "alpha", "beta", "friction")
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
    run = run_fit(a.data, cfg, a.out, progress=not a.no_progress)
    s = json.loads((run / "fit.json").read_text())
    for k in cfg.fit:
        line = f"{k:>9} = {s['values'][k]}  ± {s['sigma'][k]}"
        if "truth" in s:
            line += f"   (truth {s['truth'][k]})"
        print(line)
    print(f"loss {s['loss']:.4g}, {s['iterations']} iterations, {s['seconds']} s → {run}")
    return run


if __name__ == "__main__":
    main()
