"""Host-side tetrahedral meshes: loading, validation, named node sets and cable polylines.

A :class:`Mesh` is plain NumPy (float64 nodes in mm, int32 connectivity) and is turned into the
device-side :class:`tripod.fem.body.Body` by :func:`tripod.fem.body.make_body`. Supported inputs:

* gmsh ``.msh``, legacy ``.vtk``, ``.vtu`` volume meshes (through meshio; only ``tetra`` cells are
  used, lines/triangles/vertices are ignored),
* NumPy arrays (``Mesh.from_arrays``),
* the project's generated meshes: ``meshes/<name>.msh`` plus ``meshes/<name>.json`` metadata
  (named node sets, cable polylines, the generating geometry),
* ``.stl`` surfaces through trimesh (:func:`load_surface`, for collision/visuals and checks).

Validation (:func:`validate`) reorients inverted tetrahedra, rejects degenerate (zero-volume) ones
with the offending element ids, drops unused nodes (remapping node sets), and reports disconnected
pieces.
"""

from __future__ import annotations

import dataclasses
import json
import warnings
from pathlib import Path

import meshio
import numpy as np
import trimesh
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components

from tripod.paths import data_dir


class MeshError(ValueError):
    """A mesh that cannot be simulated (degenerate elements, bad indices, non-finite nodes...)."""


@dataclasses.dataclass(frozen=True)
class ValidationReport:
    """What :func:`validate` found and changed.

    Attributes:
      n_reoriented: inverted tetrahedra whose node order was flipped.
      n_unused_dropped: nodes referenced by no tetrahedron, removed.
      n_components: connected pieces (1 for a single body).
      min_volume, max_volume: element volumes after reorientation (mm³).
    """

    n_reoriented: int
    n_unused_dropped: int
    n_components: int
    min_volume: float
    max_volume: float


@dataclasses.dataclass(frozen=True)
class Mesh:
    """A validated tetrahedral mesh.

    Attributes:
      nodes: (N, 3) rest positions (mm).
      tets: (E, 4) node indices, positively oriented.
      node_sets: name → sorted node indices.
      cables: name → (P, 3) polyline points (mm), in the mesh frame.
      name: label for logs and benchmarks.
      report: what validation found.
    """

    nodes: np.ndarray
    tets: np.ndarray
    node_sets: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    cables: dict[str, np.ndarray] = dataclasses.field(default_factory=dict)
    name: str = "mesh"
    report: ValidationReport | None = None

    @property
    def n_nodes(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def n_tets(self) -> int:
        return int(self.tets.shape[0])

    def volumes(self) -> np.ndarray:
        """(E,) element volumes (mm³)."""
        return tet_volumes(self.nodes, self.tets)

    @property
    def volume(self) -> float:
        return float(self.volumes().sum())

    def node_set(self, name: str) -> np.ndarray:
        """Indices of a named node set; a clear error lists the known names."""
        try:
            return self.node_sets[name]
        except KeyError:
            raise KeyError(f"unknown node set {name!r}; this mesh has {sorted(self.node_sets)}"
                           ) from None

    def nodes_in_box(self, lo, hi) -> np.ndarray:
        """Indices of nodes inside the axis-aligned box [lo, hi] (mm)."""
        lo, hi = np.asarray(lo, float), np.asarray(hi, float)
        inside = np.all((self.nodes >= lo) & (self.nodes <= hi), axis=1)
        return np.flatnonzero(inside)

    def with_node_sets(self, **sets) -> Mesh:
        merged = dict(self.node_sets)
        for k, v in sets.items():
            v = np.unique(np.asarray(v, dtype=np.int64))
            if v.size and (v.min() < 0 or v.max() >= self.n_nodes):
                raise MeshError(f"node set {k!r} has indices outside 0..{self.n_nodes - 1}")
            merged[k] = v
        return dataclasses.replace(self, node_sets=merged)

    def with_cables(self, **cables) -> Mesh:
        merged = dict(self.cables)
        for k, v in cables.items():
            merged[k] = _check_polyline(k, v)
        return dataclasses.replace(self, cables=merged)

    def transformed(self, rotation=None, translation=None) -> Mesh:
        """Rigidly moved copy (nodes and cables): ``x ↦ R x + t``."""
        r = np.eye(3) if rotation is None else np.asarray(rotation, float)
        t = np.zeros(3) if translation is None else np.asarray(translation, float)
        return dataclasses.replace(
            self, nodes=self.nodes @ r.T + t,
            cables={k: v @ r.T + t for k, v in self.cables.items()})

    @classmethod
    def from_arrays(cls, nodes, tets, node_sets=None, cables=None, name="mesh",
                    allow_disconnected: bool = False) -> Mesh:
        """Validate arrays and build a mesh (see :func:`validate`)."""
        nodes, tets, remap, report = validate(nodes, tets, allow_disconnected=allow_disconnected)
        sets = {}
        for k, idx in (node_sets or {}).items():
            idx = np.asarray(idx, dtype=np.int64)
            mapped = remap[idx]
            sets[k] = np.unique(mapped[mapped >= 0])
        cab = {k: _check_polyline(k, v) for k, v in (cables or {}).items()}
        return cls(nodes=nodes, tets=tets, node_sets=sets, cables=cab, name=name, report=report)


def tet_volumes(nodes: np.ndarray, tets: np.ndarray) -> np.ndarray:
    """(E,) signed volumes (mm³); positive for the orientation used throughout."""
    x = nodes[tets]
    return np.einsum("ij,ij->i", np.cross(x[:, 1] - x[:, 0], x[:, 2] - x[:, 0]),
                     x[:, 3] - x[:, 0]) / 6.0


def validate(nodes, tets, rel_tol: float = 1e-9, allow_disconnected: bool = False):
    """Check and repair a tetrahedral mesh.

    Args:
      nodes: (N, 3) node positions (mm).
      tets: (E, 4) integer connectivity.
      rel_tol: an element with |volume| below ``rel_tol * mean |volume|`` is degenerate.
      allow_disconnected: if False, a mesh of several pieces raises; if True, it warns.

    Returns:
      ``(nodes, tets, remap, report)``: cleaned arrays, ``remap`` (N_in,) old → new node index
      (−1 for dropped nodes) and a :class:`ValidationReport`.

    Raises:
      MeshError: wrong shapes, non-finite nodes, out-of-range or repeated indices, degenerate
        elements (the message lists the first offending element ids), disconnected pieces.
    """
    nodes = np.asarray(nodes, dtype=np.float64)
    tets = np.asarray(tets)
    if nodes.ndim != 2 or nodes.shape[1] != 3 or len(nodes) < 4:
        raise MeshError(f"nodes must have shape (N>=4, 3), got {nodes.shape}")
    if tets.ndim != 2 or tets.shape[1] != 4 or len(tets) < 1:
        raise MeshError(f"tets must have shape (E>=1, 4), got {tets.shape}")
    if not np.issubdtype(tets.dtype, np.integer):
        if not np.all(np.equal(np.mod(tets, 1), 0)):
            raise MeshError("tets must hold integer node indices")
    tets = tets.astype(np.int64)
    if not np.all(np.isfinite(nodes)):
        bad = np.flatnonzero(~np.all(np.isfinite(nodes), axis=1))
        raise MeshError(f"non-finite node coordinates at nodes {bad[:10].tolist()}")
    if tets.min() < 0 or tets.max() >= len(nodes):
        raise MeshError(f"tet indices must lie in 0..{len(nodes) - 1}, "
                        f"got range {tets.min()}..{tets.max()}")
    srt = np.sort(tets, axis=1)
    rep = np.flatnonzero(np.any(srt[:, 1:] == srt[:, :-1], axis=1))
    if rep.size:
        raise MeshError(f"{rep.size} tetrahedra repeat a node (degenerate), e.g. elements "
                        f"{rep[:10].tolist()}")
    vol = tet_volumes(nodes, tets)
    scale = np.mean(np.abs(vol))
    degenerate = np.flatnonzero(np.abs(vol) <= rel_tol * max(scale, 1e-300))
    if degenerate.size:
        raise MeshError(f"{degenerate.size} zero-volume (degenerate) tetrahedra, e.g. elements "
                        f"{degenerate[:10].tolist()}")
    inverted = vol < 0
    if inverted.any():
        tets = tets.copy()
        tets[inverted] = tets[inverted][:, [0, 2, 1, 3]]
        vol = np.abs(vol)
    used = np.zeros(len(nodes), dtype=bool)
    used[tets.ravel()] = True
    remap = np.full(len(nodes), -1, dtype=np.int64)
    remap[used] = np.arange(used.sum())
    nodes, tets = nodes[used], remap[tets]
    n_comp = _n_components(len(nodes), tets)
    if n_comp > 1:
        msg = f"mesh has {n_comp} disconnected pieces"
        if not allow_disconnected:
            raise MeshError(msg + " (pass allow_disconnected=True to simulate them anyway)")
        warnings.warn(msg, stacklevel=2)
    report = ValidationReport(
        n_reoriented=int(inverted.sum()), n_unused_dropped=int((~used).sum()),
        n_components=n_comp, min_volume=float(vol.min()), max_volume=float(vol.max()))
    return nodes, tets.astype(np.int32), remap, report


def _n_components(n: int, tets: np.ndarray) -> int:
    edges = np.concatenate([tets[:, [0, k]] for k in (1, 2, 3)])
    g = coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(n, n))
    return int(connected_components(g, directed=False)[0])


def _check_polyline(name: str, pts) -> np.ndarray:
    pts = np.asarray(pts, dtype=np.float64)
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2 or not np.all(np.isfinite(pts)):
        raise MeshError(f"cable {name!r} must be (P>=2, 3) finite points, got {pts.shape}")
    seg = np.linalg.norm(np.diff(pts, axis=0), axis=1)
    if np.any(seg <= 0):
        raise MeshError(f"cable {name!r} has repeated consecutive points")
    return pts


def read_volume(path: str | Path):
    """Read nodes (N, 3) and tetrahedra (E, 4) from .msh/.vtk/.vtu via meshio."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"mesh file not found: {path}")
    try:
        m = meshio.read(path)
    except Exception as e:  # meshio raises many kinds
        raise MeshError(f"cannot read mesh {path}: {e}") from e
    tets = [c.data for c in m.cells if c.type == "tetra"]
    if not tets:
        raise MeshError(f"{path} contains no tetrahedra (cells: {[c.type for c in m.cells]})")
    return np.asarray(m.points, dtype=np.float64), np.concatenate(tets)


def load_mesh(path: str | Path, node_sets=None, cables=None, name: str | None = None,
              geometry=None, allow_disconnected: bool = False) -> Mesh:
    """Load and validate a volume mesh.

    Args:
      path: ``.msh``, ``.vtk`` or ``.vtu`` file, or the name of a mesh in the project's
        ``meshes/`` folder (e.g. ``"leg_coarse"``).
      node_sets, cables: extra named node sets / polylines (mm) to attach.
      name: label (defaults to the file stem).
      geometry: a :class:`~tripod.robot.geometry.LegGeometry` or ``TripodGeometry`` whose
        ``node_sets``/``cables`` are computed for this mesh (used for external meshes).
    """
    path = Path(path)
    if not path.suffix and not path.exists():
        path = data_dir("meshes") / f"{path}.msh"
    nodes, tets = read_volume(path)
    meta_path = path.with_suffix(".json")
    sets, cab = {}, {}
    if meta_path.exists():
        meta = json.loads(meta_path.read_text())
        sets = {k: np.asarray(v, dtype=np.int64) for k, v in meta.get("node_sets", {}).items()}
        cab = {k: np.asarray(v, dtype=np.float64) for k, v in meta.get("cables", {}).items()}
    mesh = Mesh.from_arrays(nodes, tets, node_sets={**sets, **(node_sets or {})},
                            cables={**cab, **(cables or {})}, name=name or path.stem,
                            allow_disconnected=allow_disconnected)
    if geometry is not None:
        mesh = mesh.with_node_sets(**geometry.node_sets(mesh.nodes)).with_cables(
            **{k: v for k, v in geometry.cables().items() if k not in mesh.cables})
    return mesh


def load_surface(path: str | Path):
    """Load a triangle surface (.stl, .obj, .ply) with trimesh; raises on non-watertight input."""
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"surface file not found: {path}")
    s = trimesh.load(path, force="mesh")
    if not s.is_watertight:
        raise MeshError(f"surface {path} is not watertight")
    return s


def boundary_faces(tets: np.ndarray) -> np.ndarray:
    """(F, 3) outward-oriented boundary triangles of a positively oriented tet mesh."""
    faces = np.concatenate([tets[:, [1, 2, 3]], tets[:, [0, 3, 2]], tets[:, [0, 1, 3]],
                            tets[:, [0, 2, 1]]])
    key = np.sort(faces, axis=1)
    _, inv, cnt = np.unique(key, axis=0, return_inverse=True, return_counts=True)
    return faces[cnt[inv.ravel()] == 1]


def surface_nodes(tets: np.ndarray) -> np.ndarray:
    """Sorted indices of nodes on the boundary surface."""
    return np.unique(boundary_faces(tets))


def box_mesh(size=(100.0, 20.0, 20.0), cells=(10, 2, 2), origin=(0.0, 0.0, 0.0),
             name: str = "box") -> Mesh:
    """A structured box of ``nx·ny·nz`` cubes, six tetrahedra each (Kuhn split; conforming).

    NumPy only (no gmsh), for analytic tests. Node sets ``x0, x1, y0, y1, z0, z1`` are the six
    faces (``x0``: x = origin_x, ...).
    """
    nx, ny, nz = (int(c) for c in cells)
    if min(nx, ny, nz) < 1 or min(size) <= 0:
        raise ValueError(f"box needs positive size and cells, got {size}, {cells}")
    g = np.stack(np.meshgrid(*(np.linspace(o, o + s, c + 1) for o, s, c in
                               zip(origin, size, (nx, ny, nz), strict=True)), indexing="ij"), -1)
    nodes = g.reshape(-1, 3)

    def nid(i, j, k):
        return (i * (ny + 1) + j) * (nz + 1) + k

    i, j, k = (a.ravel() for a in np.meshgrid(np.arange(nx), np.arange(ny), np.arange(nz),
                                               indexing="ij"))
    corner = [nid(i + (c >> 0 & 1), j + (c >> 1 & 1), k + (c >> 2 & 1)) for c in range(8)]
    # Kuhn: six tets sharing the main diagonal 0–7, following the axis permutations.
    paths = [(1, 3), (1, 5), (2, 3), (2, 6), (4, 5), (4, 6)]
    tets = np.concatenate([np.stack([corner[0], corner[a], corner[b], corner[7]], 1)
                           for a, b in paths])
    mesh = Mesh.from_arrays(nodes, tets, name=name)
    lo, hi = np.asarray(origin, float), np.asarray(origin, float) + np.asarray(size, float)
    sets = {}
    for ax, letter in enumerate("xyz"):
        sets[f"{letter}0"] = np.flatnonzero(np.isclose(mesh.nodes[:, ax], lo[ax]))
        sets[f"{letter}1"] = np.flatnonzero(np.isclose(mesh.nodes[:, ax], hi[ax]))
    return mesh.with_node_sets(**sets)
