"""A scripted, open-loop walking gait for the tripod (no learning).

Status: this pattern moves the robot 30–45 mm in 1,000 steps in some directions without a fall,
but it is not yet steerable and misses issue #3's 100 mm target (see the README).

Mechanism (stick–slip with load shifting; the robot is statically a tripod, so no foot can be
lifted quasi-statically). One cycle for a travel direction d:

1. *Reach*, leg by leg: optionally the other two legs first shorten all their cables by
   ``unload`` (their side of the platform drops, the weight shifts onto them); leg i bends so
   that its foot is pushed toward d (the shortened side of a leg is its concave side, so the
   cables on the −d side are pulled). The lightly loaded foot i slips toward d while the loaded
   feet hold. The other legs then lengthen back.
2. *Push*: all three legs straighten together. Every foot wants to move the same way relative
   to the platform, so the feet stay stuck and the platform moves toward d.

:func:`gait_commands` returns the (T, 9) cable shortenings (mm) in the body's cable order,
ramped linearly inside each phase (so the actuators never jump).
"""

from __future__ import annotations

import dataclasses
import re

import numpy as np

_CABLE = re.compile(r"leg(\d)_c(\d{3})$")


@dataclasses.dataclass(frozen=True)
class GaitParams:
    """Parameters of the scripted gait.

    Attributes:
      direction_deg: travel direction in the floor plane (deg, 0 = +x, 90 = +y).
      amplitude: bending shortening (mm) of the most-pulled cable of a reaching leg, ≤ 25.
      unload: common shortening (mm) of the two supporting legs while a leg reaches.
      phase_steps: steps per ramp (one ramp = one move of the pattern).
      max_command: actuator range (mm).
    """

    direction_deg: float = 0.0
    amplitude: float = 10.0
    unload: float = 0.0
    phase_steps: int = 30
    max_command: float = 25.0

    def __post_init__(self):
        if not 0 <= self.amplitude <= self.max_command:
            raise ValueError(f"gait amplitude must lie in 0..{self.max_command}, got "
                             f"{self.amplitude}")
        if not 0 <= self.unload <= self.max_command:
            raise ValueError(f"gait unload must lie in 0..{self.max_command}, got {self.unload}")
        if self.phase_steps < 1:
            raise ValueError(f"gait phase_steps must be >= 1, got {self.phase_steps}")


def cable_layout(cable_names) -> tuple[np.ndarray, np.ndarray]:
    """Leg index and world angle (rad) of every cable, parsed from names ``leg{i}_c{deg}``."""
    legs, angles = [], []
    for n in cable_names:
        m = _CABLE.match(n)
        if m is None:
            raise ValueError(f"cable name {n!r} is not of the form 'leg<i>_c<deg>'")
        legs.append(int(m.group(1)))
        angles.append(np.deg2rad(float(m.group(2))))
    return np.asarray(legs), np.asarray(angles)


def _bend(angles, toward: float, amplitude: float) -> np.ndarray:
    """Shortenings of one leg's cables bending its tip toward ``toward`` (rad)."""
    return amplitude * np.maximum(np.cos(angles - toward), 0.0)


def cycle_keyframes(cable_names, gp: GaitParams) -> np.ndarray:
    """Key poses (K, C) of one gait cycle, starting from and returning to all-zero."""
    legs, ang = cable_layout(cable_names)
    d = np.deg2rad(gp.direction_deg)
    # pulling the cables on the −d side bends the leg so its foot is pushed toward +d
    bend_dir = d + np.pi
    keys = []
    bent = np.zeros(len(legs))
    for i in np.unique(legs):
        own = legs == i
        unload = np.where(own, 0.0, gp.unload)
        if gp.unload > 0:
            keys.append(np.maximum(bent, unload))  # shift the weight off leg i
        bent = bent.copy()
        bent[own] = _bend(ang[own], bend_dir, gp.amplitude)
        keys.append(np.maximum(bent, unload))  # leg i reaches
        if gp.unload > 0:
            keys.append(bent.copy())  # weight back
    keys.append(np.zeros(len(legs)))  # push: all straighten together
    return np.clip(np.asarray(keys), 0.0, gp.max_command)


def gait_commands(cable_names, steps: int, gp: GaitParams | None = None) -> np.ndarray:
    """(steps, C) cable shortenings (mm): the cycle repeated, linear ramps between keys."""
    gp = gp or GaitParams()
    keys = cycle_keyframes(cable_names, gp)
    out = []
    cur = np.zeros(keys.shape[1])
    while len(out) < steps:
        for k in keys:
            for j in range(gp.phase_steps):
                out.append(cur + (k - cur) * (j + 1) / gp.phase_steps)
            cur = k
    return np.asarray(out[:steps])
