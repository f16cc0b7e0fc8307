"""Validation of the system identification on synthetic data (issue #5's criteria).

Leg (coarse): three true parameter sets unknown to the fit, quasi-static and dynamic data with
0.5 mm marker noise (and 2 N tension noise), each fit started 3× away in E (and at the study's
ν); the tripod: friction μ from a tilt-table slide (gravity tilted 25° toward +x, the robot
pushed downhill at 100 mm/s, slides on its feet), on the floor's ``--friction-model``
(data and fit on the same model). Writes ``experiments/sysid/validation-<machine>.json``
(``-<only>``, ``-<model>`` when given) with each fit's values, 1σ, errors and wall time::

    python experiments/sysid_validation.py [--machine cpu-2core] [--only leg|tripod]
        [--friction-model projected|smooth]
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from tripod import sysid
from tripod.cli.sysid import run_fit
from tripod.fem.contact import FRICTION_MODELS

HERE = Path(__file__).resolve().parent
TRUTHS = [dict(E=8000.0, nu=0.15), dict(E=15997.6, nu=0.0822), dict(E=30000.0, nu=0.3)]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--machine", default="cpu-2core")
    p.add_argument("--only", choices=["leg", "tripod"], default=None)
    p.add_argument("--out", default=str(HERE / "sysid"))
    p.add_argument("--friction-model", choices=FRICTION_MODELS, default=None,
                   help="the tripod floor's (default: the scene default, projected)")
    a = p.parse_args(argv)
    out = Path(a.out)
    data = out / "data"
    rows = []
    cases = []
    if a.only in (None, "leg"):
        for _i, truth in enumerate(TRUTHS):
            for kind in ("static", "dynamic"):
                cases.append(("leg", kind, truth, dict(E=3.0 * truth["E"], nu=0.0822), ("E", "nu")))
    if a.only in (None, "tripod"):
        cases.append(("tripod", "dynamic", dict(friction=0.3), dict(friction=0.15), ("friction",)))
    for scene, kind, truth, init, names in cases:
        tag = f"{scene}-{kind}-" + "-".join(f"{k}{v:g}" for k, v in truth.items())
        if scene == "tripod" and a.friction_model:
            tag += f"-{a.friction_model}"
        t0 = time.perf_counter()
        if scene == "leg":
            exp = sysid.generate("leg", kind, truth, rows=24 if kind == "static" else 200,
                                 seed=len(rows))
        else:
            th = np.deg2rad(25.0)
            exp = sysid.generate("tripod", "dynamic", truth, rows=60, seed=len(rows),
                                 commands=np.zeros((60, 9)), gravity=(9810 * np.sin(th), 0.0,
                                                                       -9810 * np.cos(th)),
                                 initial_velocity=(100.0, 0.0, 0.0),
                                 friction_model=a.friction_model or "projected")
        gen_s = time.perf_counter() - t0
        f = sysid.save_experiment(exp, data / f"{tag}.npz")
        cfg = sysid.FitConfig(fit=names, init=init, starts=4 if scene == "leg" else 2)
        run = run_fit(f, cfg, out=out / "runs", name=tag)
        s = json.loads((run / "fit.json").read_text())
        row = dict(case=tag, scene=scene, kind=kind, truth=truth, init=init,
                   friction_model=exp.friction_model if scene == "tripod" else None,
                   values={k: s["values"][k] for k in names},
                   sigma={k: s["sigma"][k] for k in names}, error=s["error"],
                   iterations=s["iterations"], fit_seconds=s["seconds"],
                   compile_seconds=s["compile_seconds"], generate_seconds=round(gen_s, 1),
                   reduced_chi2=s["reduced_chi2"])
        rows.append(row)
        print(json.dumps(row), flush=True)
    res = dict(machine=a.machine, cases=rows)
    if any(r["scene"] == "leg" for r in rows):
        leg = [r for r in rows if r["scene"] == "leg"]
        res["leg_max_rel_error_E"] = max(r["error"]["E"]["rel"] for r in leg)
        res["leg_max_abs_error_nu"] = max(r["error"]["nu"]["abs"] for r in leg)
        res["leg_max_fit_seconds"] = max(r["fit_seconds"] for r in leg)
    if any(r["scene"] == "tripod" for r in rows):
        res["tripod_rel_error_friction"] = [r["error"]["friction"]["rel"] for r in rows
                                            if r["scene"] == "tripod"]
    name = (f"validation-{a.machine}" + (f"-{a.only}" if a.only else "")
            + (f"-{a.friction_model}" if a.friction_model else "") + ".json")
    (out / name).write_text(json.dumps(res, indent=1))
    print(f"wrote {out / name}")


if __name__ == "__main__":
    main()
