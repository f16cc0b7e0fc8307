"""``python -m tripod.mesh`` (``tripod-mesh``): generate the robot's meshes with gmsh
(see :mod:`tripod.robot.meshgen`).

Without ``--kind`` it regenerates the committed meshes (deterministic) into ``--out``
(default: the project's ``meshes/``). Each mesh is ``<name>.msh`` (volume), ``<name>.stl``
(surface) and ``<name>.json`` (geometry, node sets, cable polylines).

Examples::

    python -m tripod.mesh                                          # rewrite meshes/
    python -m tripod.mesh --kind tripod --size 12 --name tripod_h12 --out /tmp/m
"""

from __future__ import annotations

from tripod.cli.common import ArgumentParser, add_common, guard
from tripod.paths import data_dir
from tripod.robot.geometry import LegGeometry, TripodGeometry
from tripod.robot.meshgen import (
    STANDARD_MESHES,
    generate_leg,
    generate_tripod,
    standard_mesh,
    write_mesh,
)

PROG = "python -m tripod.mesh"


def parser() -> ArgumentParser:
    p = ArgumentParser(prog=PROG, description=__doc__)
    p.add_argument("--kind", choices=["leg", "tripod"], help="generate one custom mesh")
    p.add_argument("--size", type=float, default=20.0, help="element size (mm)")
    p.add_argument("--circle-points", type=int, default=12, help="minimum points per circle")
    p.add_argument("--name", help="output name (default <kind>_h<size>)")
    add_common(p, out=None, seed=False, progress=False,
               out_help="output folder (default: the project's meshes/)")
    return p


def run(argv=None) -> list:
    """Generate and write the meshes; returns the written ``{ext: path}`` dicts."""
    p = parser()
    a = p.parse_args(argv)
    if not a.size > 0 or a.circle_points < 3:
        p.error(f"--size must be > 0 and --circle-points >= 3, got {a.size}, {a.circle_points}")
    out = a.out or str(data_dir("meshes"))
    if a.kind == "leg":
        geom = LegGeometry(element_size=a.size)
        jobs = [(generate_leg(geom, a.name or f"leg_h{a.size:g}", a.circle_points), geom)]
    elif a.kind == "tripod":
        geom = TripodGeometry(element_size=a.size)
        jobs = [(generate_tripod(geom, a.name or f"tripod_h{a.size:g}", a.circle_points), geom)]
    else:
        jobs = [standard_mesh(n) for n in STANDARD_MESHES]
    written = []
    for mesh, geom in jobs:
        written.append(write_mesh(mesh, out, geom))
        print(f"{mesh.name}: {mesh.n_nodes} nodes, {mesh.n_tets} tets, "
              f"volume {mesh.volume:.4g} mm³ → {out}")
    return written


main = guard(PROG)(run)
