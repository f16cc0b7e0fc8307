"""Parametric gmsh meshes of the leg and the tripod (``python -m tripod.mesh``,
:mod:`tripod.cli.mesh`).

Every dimension and the element size come from :class:`~tripod.robot.geometry.LegGeometry` /
:class:`~tripod.robot.geometry.TripodGeometry`. Each mesh is written as three files:

* ``<name>.msh`` — the tetrahedral volume (gmsh format 4.1; meshio reads it),
* ``<name>.stl`` — its boundary surface (for collision, visuals and checks),
* ``<name>.json`` — metadata: generating geometry, counts, named node sets, cable polylines (mm).

"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import gmsh
import meshio
import numpy as np
import trimesh

from tripod.fem.mesh import Mesh, boundary_faces
from tripod.robot.geometry import LegGeometry, TripodGeometry

#: The committed meshes: name → (kind, element size, minimum points per circle, leg element
#: size) in mm. ``*_coarse`` are for RL and tests, ``leg_fine``/``tripod_fine`` for validation.
STANDARD_MESHES = {
    "leg_coarse": ("leg", 30.0, 6, None),
    "leg_fine": ("leg", 8.0, 24, None),
    "tripod_coarse": ("tripod", 55.0, 6, 25.0),
    "tripod_fine": ("tripod", 20.0, 12, None),
}


def _gmsh_session():
    gmsh.initialize(interruptible=False)
    gmsh.option.setNumber("General.Terminal", 0)
    gmsh.option.setNumber("General.NumThreads", 1)
    return gmsh


def _mesh_volume(gmsh, size: float, circle_points: int = 12, seed: int = 0
                 ) -> tuple[np.ndarray, np.ndarray]:
    gmsh.option.setNumber("Mesh.MeshSizeMax", size)
    gmsh.option.setNumber("Mesh.MeshSizeMin", size * 0.3)
    gmsh.option.setNumber("Mesh.MeshSizeFromCurvature", 0)
    gmsh.option.setNumber("Mesh.MinimumCirclePoints", circle_points)
    gmsh.option.setNumber("Mesh.MinimumCurvePoints", 2)
    gmsh.option.setNumber("Mesh.Algorithm3D", 1)  # Delaunay: deterministic
    gmsh.option.setNumber("Mesh.RandomSeed", seed)
    gmsh.option.setNumber("Mesh.Optimize", 1)
    gmsh.option.setNumber("Mesh.OptimizeNetgen", 1)
    gmsh.model.mesh.generate(3)
    tags, coords, _ = gmsh.model.mesh.getNodes()
    nodes = coords.reshape(-1, 3)
    index = np.full(int(tags.max()) + 1, -1, dtype=np.int64)
    index[tags.astype(np.int64)] = np.arange(len(tags))
    types, _, conn = gmsh.model.mesh.getElements(dim=3)
    tets = [index[c.astype(np.int64)].reshape(-1, 4)
            for t, c in zip(types, conn, strict=True) if t == 4]
    if not tets:
        raise RuntimeError("gmsh produced no linear tetrahedra")
    return nodes, np.concatenate(tets)


def generate_leg(geom: LegGeometry | None = None, name: str = "leg",
                 circle_points: int = 12) -> Mesh:
    """Mesh one leg: a cylinder along −z from z = 0 (fixed top) to z = −length."""
    geom = geom or LegGeometry()
    geom.validate()
    gmsh = _gmsh_session()
    try:
        gmsh.model.add(name)
        gmsh.model.occ.addCylinder(0, 0, 0, 0, 0, -geom.length, geom.radius)
        gmsh.model.occ.synchronize()
        nodes, tets = _mesh_volume(gmsh, geom.element_size, circle_points)
    finally:
        gmsh.finalize()
    mesh = Mesh.from_arrays(nodes, tets, name=name)
    return mesh.with_node_sets(**geom.node_sets(mesh.nodes)).with_cables(**geom.cables())


def generate_tripod(geom: TripodGeometry | None = None, name: str = "tripod",
                    circle_points: int = 12, leg_element_size: float | None = None) -> Mesh:
    """Mesh the whole robot: trefoil platform and three legs fused into one body.

    ``leg_element_size`` (mm) meshes the legs finer than the platform; a coarse leg surface
    otherwise cuts chords deep enough that the cables (2 mm under the surface) leave the mesh.
    """
    geom = geom or TripodGeometry()
    geom.validate()
    gmsh = _gmsh_session()
    try:
        gmsh.model.add(name)
        occ = gmsh.model.occ
        z0, t = geom.platform_bottom, geom.platform_thickness
        centres, tangents, _ = geom.trefoil_outline()
        lobes = [occ.addDisk(a[0], a[1], z0, geom.lobe_radius, geom.lobe_radius)
                 for a in geom.leg_axes()]
        fillets = [occ.addDisk(c[0], c[1], z0, geom.fillet_radius, geom.fillet_radius)
                   for c in centres]
        pts = [occ.addPoint(p[0], p[1], z0) for p in tangents]
        lines = [occ.addLine(pts[i], pts[(i + 1) % len(pts)]) for i in range(len(pts))]
        hexagon = occ.addPlaneSurface([occ.addCurveLoop(lines)])
        hub, _ = occ.cut([(2, hexagon)], [(2, f) for f in fillets])
        outline, _ = occ.fuse(hub, [(2, s) for s in lobes])
        plate = occ.extrude(outline, 0, 0, t)
        plate_vols = [e for e in plate if e[0] == 3]
        legs = [(3, occ.addCylinder(a[0], a[1], z0, 0, 0, -geom.leg.length, geom.leg.radius))
                for a in geom.leg_axes()]
        occ.fuse(plate_vols, legs)
        occ.removeAllDuplicates()
        occ.synchronize()
        leg_size = min(geom.element_size, leg_element_size or geom.element_size)
        if leg_size < geom.element_size:
            # finer elements inside each leg (Cylinder fields), combined with Min
            fields = []
            for a in geom.leg_axes():
                f = gmsh.model.mesh.field.add("Cylinder")
                fld = gmsh.model.mesh.field
                fld.setNumber(f, "XCenter", a[0])
                fld.setNumber(f, "YCenter", a[1])
                fld.setNumber(f, "ZCenter", z0 - geom.leg.length / 2)
                fld.setNumber(f, "XAxis", 0)
                fld.setNumber(f, "YAxis", 0)
                fld.setNumber(f, "ZAxis", geom.leg.length + 2)
                fld.setNumber(f, "Radius", geom.leg.radius + 1)
                fld.setNumber(f, "VIn", leg_size)
                fld.setNumber(f, "VOut", geom.element_size)
                fields.append(f)
            fmin = gmsh.model.mesh.field.add("Min")
            gmsh.model.mesh.field.setNumbers(fmin, "FieldsList", fields)
            gmsh.model.mesh.field.setAsBackgroundMesh(fmin)
            gmsh.option.setNumber("Mesh.MeshSizeExtendFromBoundary", 0)
        nodes, tets = _mesh_volume(gmsh, geom.element_size, circle_points)
    finally:
        gmsh.finalize()
    mesh = Mesh.from_arrays(nodes, tets, name=name)
    return mesh.with_node_sets(**geom.node_sets(mesh.nodes)).with_cables(**geom.cables())


def write_mesh(mesh: Mesh, out_dir: str | Path, geometry=None) -> dict[str, Path]:
    """Write ``<name>.msh``, ``<name>.stl`` and ``<name>.json`` (see module docstring)."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {k: out / f"{mesh.name}.{k}" for k in ("msh", "stl", "json")}
    meshio.write(paths["msh"], meshio.Mesh(mesh.nodes, [("tetra", mesh.tets)]),
                 file_format="gmsh")
    surf = trimesh.Trimesh(mesh.nodes, boundary_faces(mesh.tets), process=True)
    surf.export(paths["stl"])
    meta = {
        "name": mesh.name,
        "units": "mm",
        "n_nodes": mesh.n_nodes,
        "n_tets": mesh.n_tets,
        "volume_mm3": mesh.volume,
        "geometry": _as_dict(geometry),
        "node_sets": {k: v.tolist() for k, v in sorted(mesh.node_sets.items())},
        "cables": {k: v.round(6).tolist() for k, v in sorted(mesh.cables.items())},
    }
    paths["json"].write_text(json.dumps(meta, indent=1))
    return paths


def _as_dict(geometry):
    if geometry is None:
        return None
    d = dataclasses.asdict(geometry)
    d["type"] = type(geometry).__name__
    return d


def standard_mesh(name: str) -> tuple[Mesh, object]:
    """Generate one of :data:`STANDARD_MESHES` (and return its geometry)."""
    kind, size, circle, leg_size = STANDARD_MESHES[name]
    if kind == "leg":
        geom = LegGeometry(element_size=size)
        return generate_leg(geom, name=name, circle_points=circle), geom
    geom = TripodGeometry(element_size=size)
    return generate_tripod(geom, name=name, circle_points=circle,
                           leg_element_size=leg_size), geom
