"""Honest uncertainty of system identification from markers only (issue #21's validation). Random
hidden materials (E log-uniform in 5–50 MPa, ν uniform in 0–0.45, seeded), the leg (coarse), 0.5
mm marker noise, no tensions. One experiment is designed once at the nominal guess
(``tripod.sysid.experiment_design``: 2 s, the cable modes given), then for every material the
data is simulated at the truth and fitted from the nominal guess (E 15,997.6 kPa, ν 0.0822 — up
to 3× off in E). Reported per fit: the error, the Gauss–Newton 1σ, whether the truth lies within
2σ, the fit's wall time; and the summary (share within 2 % / 0.02, share within 2σ).
``--baseline`` runs the same materials on the earlier default experiment (24 static rows,
markers only).
Writes ``experiments/sysid/design-validation-<tag>.json``::

    python experiments/sysid_design_validation.py [--n 10] [--modes displacement] [--baseline]
    python experiments/sysid_design_validation.py --lab      # lab files: 120 Hz camera, frame,
                                                             # clock offset, 5 % dropout
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import numpy as np

from tripod import sysid

HERE = Path(__file__).resolve().parent


def materials(n: int, seed: int) -> list[dict]:
    rng = np.random.default_rng(seed)
    E = np.exp(rng.uniform(np.log(5000.0), np.log(50000.0), n))
    nu = rng.uniform(0.0, 0.45, n)
    return [dict(E=float(e), nu=float(v)) for e, v in zip(E, nu, strict=True)]


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--n", type=int, default=10)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--modes", nargs="+", default=["displacement"])
    p.add_argument("--budget", type=float, default=2.0)
    p.add_argument("--starts", type=int, default=2)
    p.add_argument("--baseline", action="store_true",
                   help="the earlier default experiment (24 static rows) instead of a design")
    p.add_argument("--lab", action="store_true",
                   help="write and read lab files; fit the camera frame and clock offset too")
    p.add_argument("--tag", default=None)
    a = p.parse_args(argv)
    tag = a.tag or ("baseline" if a.baseline else "-".join(a.modes) + ("-lab" if a.lab else "")
                    + ("" if a.budget == 2.0 else f"-{a.budget:g}s"))
    out = HERE / "sysid"
    t0 = time.perf_counter()
    nuisance = ("frame_rotation", "frame_translation", "time_shift") if a.lab else ()
    plan = None
    if not a.baseline:
        plan = sysid.design("leg", ("E", "nu"), budget=a.budget, modes=tuple(a.modes),
                            nuisance=nuisance)
        print(f"design ({time.perf_counter() - t0:.0f} s): {plan.cable_mode}, segment "
              f"{plan.candidates[0]['segment']}, expected σ {plan.sigma}")
    rows = []
    for i, truth in enumerate(materials(a.n, a.seed)):
        t1 = time.perf_counter()
        seed = 100 + i
        if a.baseline:
            exp = sysid.generate("leg", "static", truth, rows=24, seed=seed, with_tensions=False)
            model = sysid.build_model(exp)
        elif a.lab:
            rng = np.random.default_rng(seed)
            setup = sysid.generate_lab(
                out / "lab" / f"{tag}-{i}", "leg", truth, commands=plan.commands,
                rows=len(plan.commands), cable_mode=plan.cable_mode, gravity=plan.gravity,
                rate=120.0, rotation=tuple(rng.uniform(-0.3, 0.3, 3)),
                translation=tuple(rng.uniform(-300, 300, 3)),
                time_offset=float(rng.uniform(-0.02, 0.02)), dropout=0.05, seed=seed)
            exp = sysid.read_data(setup)
            model = sysid.build_model(exp)
        else:
            exp = sysid.generate("leg", "dynamic", truth, rows=len(plan.commands), seed=seed,
                                 commands=plan.commands, cable_mode=plan.cable_mode,
                                 gravity=plan.gravity, with_tensions=False)
            model = sysid.build_model(exp)
        gen_s = time.perf_counter() - t1
        cfg = sysid.FitConfig(fit=("E", "nu", *nuisance), init=dict(E=15997.6, nu=0.0822),
                              starts=a.starts, max_iters=40)
        res = sysid.fit(model, cfg, progress=False)
        e_rel = abs(res.values["E"] - truth["E"]) / truth["E"]
        d_nu = abs(res.values["nu"] - truth["nu"])
        row = dict(truth=truth, values={k: res.values[k] for k in ("E", "nu")},
                   sigma={k: res.sigma[k] for k in ("E", "nu")}, E_rel_error=e_rel,
                   nu_abs_error=d_nu, within_target=bool(e_rel <= 0.02 and d_nu <= 0.02),
                   E_within_2sigma=bool(abs(res.values["E"] - truth["E"]) <= 2 * res.sigma["E"]),
                   nu_within_2sigma=bool(d_nu <= 2 * res.sigma["nu"]),
                   reduced_chi2=res.reduced_chi2, iterations=res.iterations,
                   fit_seconds=round(res.seconds, 1), compile_seconds=round(res.compile_seconds, 1),
                   generate_seconds=round(gen_s, 1))
        if a.lab:
            row["nuisance_truth"] = {k: exp.truth[k] for k in nuisance}
            row["nuisance_fit"] = {k: np.asarray(res.values[k]).tolist() for k in nuisance}
        rows.append(row)
        print(f"{i}: E {truth['E']:8.0f} → {res.values['E']:8.0f} ± {res.sigma['E']:6.0f} "
              f"({100 * e_rel:.2f} %), ν {truth['nu']:.3f} → {res.values['nu']:.3f} ± "
              f"{res.sigma['nu']:.3f}; χ² {res.reduced_chi2:.2f}; {res.seconds:.0f} s")
    n = len(rows)
    summary = dict(
        fits=n,
        within_target=sum(r["within_target"] for r in rows) / n,
        E_within_2pct=sum(r["E_rel_error"] <= 0.02 for r in rows) / n,
        nu_within_002=sum(r["nu_abs_error"] <= 0.02 for r in rows) / n,
        E_within_2sigma=sum(r["E_within_2sigma"] for r in rows) / n,
        nu_within_2sigma=sum(r["nu_within_2sigma"] for r in rows) / n,
        max_fit_seconds=max(r["fit_seconds"] for r in rows),
        median_E_rel_error=float(np.median([r["E_rel_error"] for r in rows])),
        median_nu_abs_error=float(np.median([r["nu_abs_error"] for r in rows])))
    print(json.dumps(summary, indent=1))
    doc = dict(tag=tag, machine="cpu-2core", noise_mm=0.5, markers=21, tensions=False,
               design=None if plan is None else dict(
                   cable_mode=plan.cable_mode, tilt_deg=plan.tilt_deg, seconds=plan.seconds,
                   segment=plan.candidates[0]["segment"], expected_sigma=plan.sigma,
                   nuisance=list(nuisance)),
               summary=summary, fits=rows, wall_seconds=round(time.perf_counter() - t0, 1),
               command="python experiments/sysid_design_validation.py " + " ".join(argv or []))
    path = out / f"design-validation-{tag}.json"
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(doc, indent=1))
    print(f"wrote {path}")


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
