"""Ready-made physics scenes (no RL here): the single leg, and helpers to read them out.

The leg scene: one leg of the robot (radius 25 mm, 175 mm) hanging along −z from its fixed top
face, with the study's three cables (23 mm off the axis, 120° apart, 17.5 → 175 mm down), the
study's material, uniform mass and gravity. Its read-out is the tip position (mean of the
``leg_tip`` node set).
"""

from __future__ import annotations

import dataclasses

import jax.numpy as jnp
import numpy as np

from tripod.fem.body import Body, make_body
from tripod.fem.mesh import Mesh, load_mesh
from tripod.fem.types import Params, SimConfig

#: Cable-end anchor disc radius used by the scenes (mm): spreads the end load over the disc so the
#: bending response does not depend on the element size at the anchor (see ``pack_cables``).
ANCHOR_RADIUS = 12.0

#: Mass of the leg scene (kg): the study's 2 kg robot spread over volume; one leg ≈ 0.16 kg.
LEG_MASS = 2.0 * 3.4361e5 / 4.159e6


@dataclasses.dataclass(frozen=True)
class Scene:
    """A body, its nominal parameters and the node sets it reads out."""

    body: Body
    params: Params
    mesh: Mesh
    readout: str

    def tip(self, x) -> jnp.ndarray:
        """Mean position (mm) of the read-out node set: x (N, 3) → (3,), (B, N, 3) → (B, 3)."""
        idx = self.body.node_set(self.readout)
        return jnp.mean(jnp.asarray(x)[..., idx, :], axis=-2)


def leg_scene(mesh: str | Mesh = "leg_coarse", config: SimConfig | None = None,
              params: Params | None = None, anchor_radius: float = ANCHOR_RADIUS,
              dtype=None) -> Scene:
    """The single-leg scene: fixed top (``leg_top``), three cables, tip read-out (``leg_tip``).

    Args:
      mesh: a committed mesh name (``leg_coarse``, ``leg_fine``), a path, or a :class:`Mesh`.
      config: solver configuration (default :class:`SimConfig`).
      params: physical parameters (default: the study's material, ``LEG_MASS``).
      anchor_radius: cable-end anchor disc radius (mm); 0 = SOFA's single-element attachment.
    """
    m = mesh if isinstance(mesh, Mesh) else load_mesh(mesh)
    params = params or Params.create(mass=LEG_MASS, dtype=dtype)
    body = make_body(m, fixed="leg_top", config=config, params=params,
                     anchor_radius=anchor_radius, dtype=dtype)
    return Scene(body=body, params=params, mesh=m, readout="leg_tip")


def tip_rotation_angle(rest: np.ndarray, cur: np.ndarray) -> float:
    """Rotation angle (rad) of the best-fit rigid transform rest → cur of a node set (Kabsch)."""
    a = rest - rest.mean(0)
    b = cur - cur.mean(0)
    u, _, vt = np.linalg.svd(a.T @ b)
    d = np.sign(np.linalg.det(vt.T @ u.T))
    r = vt.T @ np.diag([1, 1, d]) @ u.T
    return float(np.arccos(np.clip((np.trace(r) - 1) / 2, -1, 1)))
