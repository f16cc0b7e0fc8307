"""In-process A/B of the dense preconditioner's product: compressed by node clusters
(``SimConfig.precond_compression``, the default) against the plain dense product
(``precond_compression=None``), for the free robot and the floor, timed alternately in one
process (the bench's settings: 4 CG iterations, element tangent, new uniform 0..25 mm commands
every step reached at most at 500 mm/s). Prints the median µs per copy-step of each, the
median per-round ratio compressed ÷ dense and the largest difference of the final node
positions, and writes them as JSON::

    python experiments/ab_precond_compression.py --copies 1024 --variants free smooth projected
"""

from __future__ import annotations

import numpy as np
from ab_floor_cost import ab_parser, compiled_step, parse_ab_args, time_rounds, write_result


def main(argv=None) -> None:
    a = parse_ab_args(ab_parser(__doc__, ["free", "smooth"]), argv)
    fns = {}
    for v in a.variants:
        for name, tol in (("dense", None), ("compressed", 5e-7)):
            fns[v, name] = compiled_step(v, a.copies, a.steps, precond_compression=tol)
    times = time_rounds(fns, a.rounds, a.steps, a.copies)
    rows = []
    for v in a.variants:
        d, c = np.asarray(times[v, "dense"]), np.asarray(times[v, "compressed"])
        xd = np.asarray(fns[v, "dense"][0](*fns[v, "dense"][1:3]).x)
        xc = np.asarray(fns[v, "compressed"][0](*fns[v, "compressed"][1:3]).x)
        row = dict(variant=v, copies=a.copies, dense_us=float(np.median(d)),
                   compressed_us=float(np.median(c)), ratio=float(np.median(c / d)),
                   max_position_difference_mm=float(np.abs(xd - xc).max()),
                   residual_dense=fns[v, "dense"][3], residual_compressed=fns[v, "compressed"][3])
        rows.append(row)
        print(f"{a.copies} copies  {v:10s} dense {row['dense_us']:7.1f}  compressed "
              f"{row['compressed_us']:7.1f} µs per copy-step (medians)  compressed ÷ dense "
              f"per round: median {row['ratio']:.3f}  positions differ by "
              f"{row['max_position_difference_mm']:.2e} mm")
    write_result(a.out, dict(rounds=a.rounds, steps=a.steps, rows=rows))


if __name__ == "__main__":
    main()
