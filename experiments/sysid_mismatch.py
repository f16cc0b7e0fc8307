"""Model mismatch: what a fitted E and ν mean when the real body is not the coarse model.

Data is simulated on a truth model that differs from the fitting model — the finer leg mesh
(``leg_fine``, corotational) or the neo-Hookean material on the coarse mesh — and, as a control,
on the fitting model itself (``leg_coarse``, corotational). Each experiment is the designed
2 s excitation (markers only, 0.5 mm noise); it is fitted on the coarse corotational model from
the nominal guess. Reported: the bias of each parameter against the truth model's E and ν, the
reduced χ² (> 1: the model cannot explain the data to the noise), and how well the fitted
coarse model predicts a held-out motion (a different random excitation, 3 s, levels held 20
steps): RMS and maximum marker error (mm) against the noise-free truth, next to the same for the
nominal (unfitted) coarse model. A truth model that diverges under the designed excitation
runs it at a lower amplitude (×0.8 until it runs; recorded). Writes
``experiments/sysid/mismatch-cpu-2core.json``::

    python experiments/sysid_mismatch.py [--E 12000 --nu 0.25]
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import jax
import numpy as np

from tripod import sysid
from tripod.fem.pipeline import SimulationError
from tripod.sysid.experiment_design import candidate_commands

HERE = Path(__file__).resolve().parent
CASES = (("control: leg_coarse, corotational", "leg_coarse", "corotational"),
         ("finer mesh: leg_fine, corotational", "leg_fine", "corotational"),
         ("other material: leg_coarse, neo-Hookean", "leg_coarse", "neo_hookean"))


def main(argv=None):
    p = argparse.ArgumentParser(description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--E", type=float, default=12000.0)
    p.add_argument("--nu", type=float, default=0.25)
    p.add_argument("--budget", type=float, default=2.0)
    a = p.parse_args(argv)
    truth = dict(E=a.E, nu=a.nu)
    t0 = time.perf_counter()
    plan = sysid.design("leg", ("E", "nu"), budget=a.budget)
    names, held_out = candidate_commands("leg", "displacement", 300, 20, 20.0, seed=12345)
    rows = []
    for label, mesh, material in CASES:
        t1 = time.perf_counter()
        scale = 1.0
        while True:  # a truth model that cannot follow the design runs it at a lower amplitude
            try:
                exp = sysid.generate("leg", "dynamic", truth, rows=len(plan.commands), seed=7,
                                     mesh=mesh, material=material,
                                     commands=scale * plan.commands,
                                     cable_mode=plan.cable_mode, gravity=plan.gravity,
                                     with_tensions=False)
                break
            except SimulationError:
                print(f"{label}: the truth model diverged at {scale:.2f}× the design's "
                      f"amplitude")
                scale *= 0.8
                if scale < 0.3:
                    raise
        exp = dataclasses.replace(exp, mesh="leg_coarse")  # fitted on the coarse model
        model = sysid.build_model(exp)
        res = sysid.fit(model, sysid.FitConfig(fit=("E", "nu"), init=dict(E=15997.6, nu=0.0822),
                                               starts=2, max_iters=40), progress=False)
        # held-out motion: noise-free truth vs the fitted and the nominal coarse model
        ref = sysid.generate("leg", "dynamic", truth, rows=len(held_out), mesh=mesh,
                             material=material, commands=held_out, with_tensions=False,
                             add_noise=False)
        ref = dataclasses.replace(ref, mesh="leg_coarse")
        hm = sysid.build_model(ref)
        pred = {}
        for tag, vals in (("fitted", res.values), ("nominal", sysid.nominal_values(hm))):
            mk, _ = jax.jit(lambda v=vals, m=hm: sysid.simulate(m, v))()
            err = np.linalg.norm(np.asarray(mk) - ref.markers, axis=-1)
            pred[tag] = dict(rms_mm=float(np.sqrt(np.mean(err ** 2))), max_mm=float(err.max()),
                             tip_rms_mm=float(np.sqrt(np.mean(err[:, 0] ** 2))))
        row = dict(case=label, truth_mesh=mesh, truth_material=material, truth=truth,
                   design_amplitude_scale=scale,
                   values={k: res.values[k] for k in ("E", "nu")},
                   sigma={k: res.sigma[k] for k in ("E", "nu")},
                   E_bias_rel=(res.values["E"] - a.E) / a.E, nu_bias=res.values["nu"] - a.nu,
                   reduced_chi2=res.reduced_chi2, held_out=pred,
                   seconds=round(time.perf_counter() - t1, 1))
        rows.append(row)
        print(f"{label}: E {res.values['E']:.0f} ± {res.sigma['E']:.0f} "
              f"({100 * row['E_bias_rel']:+.1f} %), ν {res.values['nu']:.3f} "
              f"({row['nu_bias']:+.3f}), χ² {res.reduced_chi2:.2f}; held-out RMS "
              f"{pred['fitted']['rms_mm']:.2f} mm (nominal {pred['nominal']['rms_mm']:.2f})")
    doc = dict(machine="cpu-2core", noise_mm=0.5, design=dict(
        cable_mode=plan.cable_mode, seconds=plan.seconds, segment=plan.candidates[0]["segment"]),
        held_out=dict(steps=len(held_out), segment=20, seed=12345), cases=rows,
        wall_seconds=round(time.perf_counter() - t0, 1),
        command="python experiments/sysid_mismatch.py " + " ".join(argv or []))
    path = HERE / "sysid" / "mismatch-cpu-2core.json"
    path.write_text(json.dumps(doc, indent=1))
    print(f"wrote {path}")


if __name__ == "__main__":
    import sys

    main(sys.argv[1:])
