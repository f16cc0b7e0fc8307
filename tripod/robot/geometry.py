"""Parametric geometry of the study's robot: dimensions, cable routing and named node sets.

Everything here is plain NumPy on the host and works for *any* tetrahedral mesh laid out in the
robot's frame (the project's generated meshes and the study's own ``robot_50mm.vtk`` alike): node
sets are found from geometry, never from fixed node indices, so they survive remeshing.

Frame and units (mm): the platform occupies ``z ∈ [platform_bottom, platform_bottom + thickness]``
(the study: −6..44), legs hang from the platform bottom down ``leg_length`` (to z = −181), leg axes
lie on a circle of radius ``leg_circle_radius`` at angles 0°, 120°, 240°. Cables start
``cable_start`` below z = 0 and end ``cable_end`` below it (17.5 and 175 mm), ``cable_offset``
(23 mm) off the leg axis, in the directions ``cable_angles_deg`` (90°, 210°, 330° in world
coordinates for every leg, which is what the study's Euler angles (0, −90, θ), θ ∈ {0, 120, −120},
produce).
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

#: Cable polyline stations below z = 0 (mm) used by the study's ``string.json``.
STUDY_CABLE_STATIONS = (17.5, 32.5, 47.5, 62.5, 77.5, 92.5, 107.5, 122.5, 137.5, 152.5, 175.0)


@dataclasses.dataclass(frozen=True)
class LegGeometry:
    """A single cylindrical leg hanging along −z from its fixed top face at z = 0.

    Attributes:
      radius: leg radius (mm).
      length: leg length (mm); the tip face is at z = −length.
      cable_offset: radial distance of the cables from the axis (mm).
      cable_angles_deg: world angles of the cable offsets (degrees).
      cable_stations: depths below z = 0 of the polyline points (mm), increasing.
      element_size: target tetrahedron edge length for meshing (mm).
      tip_height: thickness of the slab at the tip whose nodes form ``leg_tip`` (mm).
    """

    radius: float = 25.0
    length: float = 175.0
    cable_offset: float = 23.0
    cable_angles_deg: tuple[float, ...] = (90.0, 210.0, 330.0)
    cable_stations: tuple[float, ...] = STUDY_CABLE_STATIONS
    element_size: float = 20.0
    tip_height: float = 2.0

    def validate(self) -> None:
        _positive(radius=self.radius, length=self.length, element_size=self.element_size)
        if not 0 <= self.cable_offset < self.radius:
            raise ValueError(f"cable_offset {self.cable_offset} must lie inside the leg radius")
        if max(self.cable_stations) > self.length + 1e-9 or min(self.cable_stations) < 0:
            raise ValueError("cable stations must lie within the leg length")

    def cables(self) -> dict[str, np.ndarray]:
        """Named cable polylines ``{'c090': (P, 3), ...}`` in mm."""
        return {
            _cable_name(None, a): _cable_polyline((0.0, 0.0), a, self.cable_offset,
                                                  self.cable_stations)
            for a in self.cable_angles_deg
        }

    def node_sets(self, nodes: np.ndarray, tol: float = 1e-3) -> dict[str, np.ndarray]:
        """Named node sets of a leg mesh: ``leg_top`` (fixed face), ``leg_tip`` (tip slab)."""
        z = nodes[:, 2]
        return {
            "leg_top": np.flatnonzero(z > -tol),
            "leg_tip": np.flatnonzero(z < -self.length + self.tip_height + tol),
        }


@dataclasses.dataclass(frozen=True)
class TripodGeometry:
    """The three-legged robot: trefoil platform plus three cylindrical legs.

    The trefoil outline is three lobe circles of radius ``lobe_radius`` centred on the leg axes,
    joined by concave fillet arcs of radius ``fillet_radius`` tangent to neighbouring lobes (this
    reproduces the study's platform outline: 68.5e3 mm² against 68.4e3 mm² measured on its mesh).

    Attributes:
      leg: leg dimensions, cable layout and tip-slab height (its ``length`` is below the platform).
      leg_circle_radius: radius of the circle carrying the leg axes (mm).
      leg_angles_deg: angular positions of the legs (degrees).
      platform_bottom: z of the platform's lower face (mm).
      platform_thickness: platform thickness (mm).
      lobe_radius, fillet_radius: trefoil outline radii (mm).
      element_size: target tetrahedron edge length (mm).
    """

    leg: LegGeometry = LegGeometry()
    leg_circle_radius: float = 115.47
    leg_angles_deg: tuple[float, ...] = (0.0, 120.0, 240.0)
    platform_bottom: float = -6.0
    platform_thickness: float = 50.0
    lobe_radius: float = 75.0
    fillet_radius: float = 75.0
    element_size: float = 20.0

    @property
    def platform_top(self) -> float:
        return self.platform_bottom + self.platform_thickness

    @property
    def leg_bottom(self) -> float:
        return self.platform_bottom - self.leg.length

    def validate(self) -> None:
        self.leg.validate()
        _positive(leg_circle_radius=self.leg_circle_radius, lobe_radius=self.lobe_radius,
                  fillet_radius=self.fillet_radius, platform_thickness=self.platform_thickness,
                  element_size=self.element_size)
        if self.lobe_radius < self.leg.radius:
            raise ValueError("lobe_radius must be at least the leg radius")
        if max(self.leg.cable_stations) > self.leg.length - self.platform_bottom:
            raise ValueError("cables must end inside the legs")

    def leg_axes(self) -> np.ndarray:
        """(3, 2) leg axis positions in the xy-plane (mm)."""
        a = np.radians(np.asarray(self.leg_angles_deg))
        return self.leg_circle_radius * np.stack([np.cos(a), np.sin(a)], axis=1)

    def cables(self) -> dict[str, np.ndarray]:
        """Named cable polylines ``{'leg0_c090': (P, 3), ...}`` (mm), nine for three legs."""
        out = {}
        for i, axis in enumerate(self.leg_axes()):
            for a in self.leg.cable_angles_deg:
                out[_cable_name(i, a)] = _cable_polyline(axis, a, self.leg.cable_offset,
                                                         self.leg.cable_stations)
        return out

    def node_sets(self, nodes: np.ndarray, tol: float = 1e-3) -> dict[str, np.ndarray]:
        """Named node sets: ``platform_top``, ``platform``, ``leg{i}_tip``, ``leg{i}``."""
        z = nodes[:, 2]
        sets = {
            "platform_top": np.flatnonzero(z > self.platform_top - tol),
            "platform": np.flatnonzero(z > self.platform_bottom - tol),
        }
        for i, axis in enumerate(self.leg_axes()):
            r = np.hypot(nodes[:, 0] - axis[0], nodes[:, 1] - axis[1])
            on_leg = (r < self.leg.radius + tol) & (z < self.platform_bottom + tol)
            sets[f"leg{i}"] = np.flatnonzero(on_leg)
            sets[f"leg{i}_tip"] = np.flatnonzero(
                on_leg & (z < self.leg_bottom + self.leg.tip_height + tol))
        return sets

    def trefoil_outline(self) -> tuple[np.ndarray, np.ndarray, float]:
        """Fillet circle centres (3, 2), their six tangency points (6, 2, sorted by angle) and
        the fillet-centre distance from the origin (mm)."""
        ra, rl, rf = self.leg_circle_radius, self.lobe_radius, self.fillet_radius
        half = np.pi / len(self.leg_angles_deg)
        c = np.cos(half)
        disc = (2 * ra * c) ** 2 - 4 * (ra**2 - (rf + rl) ** 2)
        if disc < 0:
            raise ValueError("trefoil outline has no tangent fillet for these radii")
        d = (2 * ra * c + np.sqrt(disc)) / 2
        axes = self.leg_axes()
        ang = np.radians(np.asarray(self.leg_angles_deg))
        centres, tangents = [], []
        for k in range(len(ang)):
            b = ang[k] + half
            fc = d * np.array([np.cos(b), np.sin(b)])
            centres.append(fc)
            for lc in (axes[k], axes[(k + 1) % len(ang)]):
                tangents.append(lc + (fc - lc) * rl / (rl + rf))
        tangents = np.array(tangents)
        order = np.argsort(np.arctan2(tangents[:, 1], tangents[:, 0]))
        return np.array(centres), tangents[order], float(d)


def _positive(**kw: float) -> None:
    for k, v in kw.items():
        if not (np.isfinite(v) and v > 0):
            raise ValueError(f"{k} must be positive and finite, got {v}")


def _cable_name(leg: int | None, angle_deg: float) -> str:
    a = f"c{int(round(angle_deg)) % 360:03d}"
    return a if leg is None else f"leg{leg}_{a}"


def _cable_polyline(axis_xy, angle_deg: float, offset: float, stations) -> np.ndarray:
    a = np.radians(angle_deg)
    s = np.asarray(stations, dtype=np.float64)
    pts = np.zeros((len(s), 3))
    pts[:, 0] = axis_xy[0] + offset * np.cos(a)
    pts[:, 1] = axis_xy[1] + offset * np.sin(a)
    pts[:, 2] = -s
    return pts


def load_sofa_cable(path: str | Path) -> np.ndarray:
    """Read a SOFA-style cable polyline JSON (a list of [x, y, z] points, mm) → (P, 3)."""
    path = Path(path)
    try:
        pts = np.asarray(json.loads(path.read_text()), dtype=np.float64)
    except (OSError, ValueError) as e:
        raise ValueError(f"cannot read cable polyline {path}: {e}") from e
    if pts.ndim != 2 or pts.shape[1] != 3 or len(pts) < 2 or not np.all(np.isfinite(pts)):
        raise ValueError(f"cable polyline {path} must be a list of ≥2 finite [x, y, z] points, "
                         f"got shape {pts.shape}")
    return pts


def sofa_euler_matrix(euler_deg) -> np.ndarray:
    """Rotation matrix for SOFA's ``rotation=[rx, ry, rz]`` (degrees; applied about x, then y,
    then z, fixed axes), so that ``R @ p`` rotates a point."""
    rx, ry, rz = np.radians(np.asarray(euler_deg, dtype=np.float64))
    cx, sx, cy, sy, cz, sz = np.cos(rx), np.sin(rx), np.cos(ry), np.sin(ry), np.cos(rz), np.sin(rz)
    mx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    my = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    mz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    return mz @ my @ mx


def place_sofa_cable(points: np.ndarray, euler_deg, translation) -> np.ndarray:
    """Place a cable polyline given in its own frame as the study's scene does (rotate, then
    translate). (P, 3) → (P, 3) mm."""
    return points @ sofa_euler_matrix(euler_deg).T + np.asarray(translation, dtype=np.float64)


def study_tripod_cables(string_json: str | Path, geometry: TripodGeometry | None = None
                        ) -> dict[str, np.ndarray]:
    """The study's nine cables from its ``string.json``, named like :meth:`TripodGeometry.cables`.

    Each leg gets the polyline rotated by Euler angles (0, −90, θ), θ ∈ {0, 120, −120}, and
    translated to the leg axis at z = 0 (see ``shared/reference/README.md``).
    """
    geometry = geometry or TripodGeometry()
    pts = load_sofa_cable(string_json)
    out = {}
    for i, axis in enumerate(geometry.leg_axes()):
        for theta in (0.0, 120.0, -120.0):
            world = place_sofa_cable(pts, (0.0, -90.0, theta), (axis[0], axis[1], 0.0))
            off = world[0, :2] - axis
            ang = np.degrees(np.arctan2(off[1], off[0]))
            out[_cable_name(i, ang)] = world
    return dict(sorted(out.items()))
