"""A scripted, open-loop walking gait for the tripod (no learning).

The robot is statically a tripod: no foot can be lifted quasi-statically, and with μ = 5 a loaded
foot does not slip. The gait therefore uses the legs' own dynamics (lift–place–push):

1. *Lift and place*, leg by leg (order ``leg_order``): all three cables of leg i shorten by
   ``lift`` for ``lift_steps`` (at the actuator speed limit the leg contracts faster than the
   platform corner can follow, so the foot comes off the floor), while the leg bends by
   ``amplitude`` toward ``direction + 180° + bend_offset``, which swings the foot toward the
   travel direction; then the lift is released for ``place_steps`` and the bent leg lands.
2. *Push*: all legs straighten together over ``push_steps``. Every foot wants to move the same
   way relative to the platform, so the feet stay stuck and the platform moves.

:func:`gait_commands` returns (T, 9) cable shortenings (mm) in the body's cable order. The
parameters for a direction come from a batched search (``experiments/gait_search.py``);
:data:`GAIT_DIR` holds the committed results (per friction model: :func:`model_gait_dir`), used
by :func:`tuned_gait`.
"""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import jax.numpy as jnp
import numpy as np

_CABLE = re.compile(r"leg(\d)_c(\d{3})$")
LEG_ANGLES_DEG = (0.0, 120.0, 240.0)
#: The tuned gaits shipped with the package (searched by ``experiments/gait_search.py``), for
#: the projected (and lagged) contact; the smooth contact's are in its ``smooth`` subfolder
#: (:func:`model_gait_dir`).
GAIT_DIR = Path(__file__).resolve().parent / "gaits"


def model_gait_dir(friction_model: str) -> Path:
    """The shipped gaits searched on a floor friction model (``Floor.friction_model``).

    The smooth contact holds a μ = 5 foot by Coulomb friction at its current load and walks
    only with gaits searched on it (with its 200 N cables); the projected model's gaits walk
    −8 … +18 mm on it. The lagged model has none of its own and uses the projected ones."""
    return GAIT_DIR / "smooth" if friction_model == "smooth" else GAIT_DIR


@dataclasses.dataclass(frozen=True)
class GaitParams:
    """Parameters of the scripted gait (see the module docstring).

    Attributes:
      direction_deg: travel direction in the floor plane (deg, 0 = +x, 90 = +y).
      amplitude: bending shortening (mm) of the most-pulled cable of a swinging leg.
      lift: common shortening (mm) of all cables of the swinging leg during the lift.
      bend_offset_deg: extra rotation of the bending direction (deg).
      lift_steps, place_steps, push_steps: durations (steps of 0.01 s).
      leg_order: ``"lead"`` (the leg nearest the direction first), ``"trail"`` or
        ``"fixed"`` (legs 0, 1, 2, each index plus ``leg_offset``).
      leg_offset: turns the ``"fixed"`` order by this many legs (a gait turned by 120°).
      max_command: actuator range (mm).
    """

    direction_deg: float = 0.0
    amplitude: float = 8.0
    lift: float = 25.0
    bend_offset_deg: float = 0.0
    lift_steps: int = 6
    place_steps: int = 20
    push_steps: int = 20
    leg_order: str = "lead"
    max_command: float = 25.0
    leg_offset: int = 0

    def __post_init__(self):
        for k in ("amplitude", "lift"):
            v = getattr(self, k)
            if not 0 <= v <= self.max_command:
                raise ValueError(f"gait {k} must lie in 0..{self.max_command}, got {v}")
        for k in ("lift_steps", "place_steps", "push_steps"):
            if int(getattr(self, k)) < 1:
                raise ValueError(f"gait {k} must be >= 1, got {getattr(self, k)}")
        if self.leg_order not in ("lead", "trail", "fixed"):
            raise ValueError(f"gait leg_order must be lead, trail or fixed, got "
                             f"{self.leg_order!r}")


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


def leg_sequence(direction_deg: float, order: str, offset: int = 0) -> list[int]:
    """Order in which the legs swing."""
    if order == "fixed":
        return [(i + offset) % 3 for i in range(3)]
    # the leading leg is the one within (−60°, +60°] of the direction: a half-open window, so
    # a tie (direction midway between two legs, e.g. 180°: leg 2) breaks the same way after a
    # 120° turn of the robot (the three-fold symmetry of :func:`tuned_gait`)
    window = np.mod(np.asarray(LEG_ANGLES_DEG) - direction_deg + 60.0 - 1e-6, 360.0)
    k = int(np.argmin(window))
    seq = [k, (k + 1) % 3, (k + 2) % 3]
    return seq if order == "lead" else seq[1:] + seq[:1]


def gait_commands(cable_names, steps: int, gp: GaitParams | None = None) -> np.ndarray:
    """(steps, C) cable shortenings (mm): the gait cycle repeated."""
    gp = gp or GaitParams()
    legs, ang = cable_layout(cable_names)
    toward = np.deg2rad(gp.direction_deg + 180.0 + gp.bend_offset_deg)
    bend = gp.amplitude * np.maximum(np.cos(ang - toward), 0.0)
    out: list[np.ndarray] = []
    cur = np.zeros(len(legs))
    while len(out) < steps:
        for i in leg_sequence(gp.direction_deg, gp.leg_order, gp.leg_offset):
            own = legs == i
            lifted = cur.copy()
            lifted[own] = np.clip(gp.lift + bend[own], 0.0, gp.max_command)
            out += [lifted] * int(gp.lift_steps)
            placed = cur.copy()
            placed[own] = bend[own]
            out += [placed] * int(gp.place_steps)
            cur = placed
        for j in range(int(gp.push_steps)):
            out.append(cur * (1.0 - (j + 1) / gp.push_steps))
        cur = np.zeros(len(legs))
    return np.clip(np.asarray(out[:steps]), 0.0, gp.max_command)


def _searched(direction_deg: float, gait_dir=None) -> tuple[Path | None, float]:
    """The searched gait file for a direction, or for the direction 120° or 240° before it
    (the robot's three-fold symmetry, see :func:`tuned_gait`), and the rotation (deg) that
    maps the searched direction onto the asked one."""
    d = int(round(direction_deg)) % 360
    folder = _gait_folder(gait_dir)
    for turn in (0, 120, 240):
        path = folder / f"dir{(d - turn) % 360:03d}.json"
        if path.exists():
            return path, float(turn)
    return None, 0.0


def _gait_folder(gait_dir=None) -> Path:
    folder = Path(gait_dir) if gait_dir is not None else GAIT_DIR
    if not folder.is_dir():
        raise FileNotFoundError(f"gait folder {folder} not found")
    # a folder without any searched gait is a wrong path, not "use the untuned defaults"
    if not any(folder.glob("dir[0-9][0-9][0-9].json")):
        raise FileNotFoundError(f"gait folder {folder} holds no searched gaits (dirNNN.json)")
    return folder


def tuned_gait(direction_deg: float, gait_dir=None) -> GaitParams:
    """The searched parameters for a direction (``tripod/robot/gaits/dirNNN.json``, or in
    ``gait_dir``), or the defaults pointed that way if neither it nor a 120° turn of it was
    searched. A missing folder, or one with no searched gait, raises ``FileNotFoundError``.

    The robot is three-fold symmetric (legs and cables repeat every 120°), and every gait
    parameter is relative to the travel direction (the leading leg is the one nearest it, the
    bend turns with it), so a gait searched for direction d, pointed at d + 120° or d + 240°,
    is the same gait on the next leg: where d + 120° or d + 240° was not searched itself, the
    parameters searched for d are used (4 searched directions give 12, 30° apart)."""
    path, turn = _searched(direction_deg, gait_dir)
    if path is None:
        return GaitParams(direction_deg=direction_deg)
    kw = json.loads(path.read_text())["params"]
    return GaitParams(**{**kw, "direction_deg": direction_deg,
                         "leg_offset": (kw.get("leg_offset", 0) + int(turn) // 120) % 3})


def cycle_length(gp: GaitParams) -> int:
    """Steps of one gait cycle (three lift–place phases, then the push)."""
    return 3 * (int(gp.lift_steps) + int(gp.place_steps)) + int(gp.push_steps)


def _checks(gait_dir=None) -> dict:
    """Stored gait checks (``check-robust.json``) by direction (deg, int)."""
    path = _gait_folder(gait_dir) / "check-robust.json"
    if not path.exists():
        return {}
    return {int(round(r["direction_deg"])) % 360: r
            for r in json.loads(path.read_text())["results"]}


def measured_headings(directions, gait_dir=None) -> np.ndarray:
    """Heading (rad, robot frame) each tuned gait actually walks: its direction turned by the
    sideways drift of the committed check (``check-robust.json``: nominal along / side), or
    the nominal direction where no check is stored."""
    found = _checks(gait_dir)
    out = []
    for d in directions:
        r = found.get(int(round(d)) % 360)
        out.append(np.deg2rad(d) + (np.arctan2(r["side_mm"], r["along_mm"]) if r else 0.0))
    return np.array(out)


def measured_speeds(directions, gait_dir=None) -> np.ndarray:
    """Mean distance (mm per 1,000 steps) each tuned gait walks along its direction in the
    committed check (over its μ-spread copies), or NaN where none is stored."""
    found = _checks(gait_dir)
    out = []
    for d in directions:
        r = found.get(int(round(d)) % 360)
        out.append(np.nan if r is None else
                   r.get("robust", {}).get("along_mm", {}).get("mean", r["along_mm"]))
    return np.array(out, float)


#: The controller's default gait directions: the 4 searched ones and their 120° / 240° turns.
DIRECTIONS_12 = tuple(float(d) for d in range(0, 360, 30))


class GaitController:
    """Closed-loop steering with the tuned open-loop gaits: a scripted goal-reaching baseline.

    At the start of every gait cycle it picks, among the tuned gaits for ``directions``
    (default :data:`DIRECTIONS_12`: the 4 searched ones and their 120°/240° turns), the one
    that makes the most progress toward the goal: the largest ``speed · cos(bearing −
    heading)``, with each gait's measured heading (:func:`measured_headings`, turned by the
    robot's current yaw) and measured speed (:func:`measured_speeds`; ``speed_weighted=False``
    or no stored check: equal speeds, i.e. the closest heading). It plays that cycle to its
    end (every cycle starts and ends with all cables released, so switching is smooth).
    Works on TripodWalk / TripodTrack observations (position x, y at 0:2, yaw at 5, goal at
    6:8) and returns their actions (absolute mode, [−1, 1] → 0..``max_shortening`` mm). Pure
    JAX: ``init(batch)`` gives the controller state, ``apply(state, obs)`` (obs (B, ≥ 8)) →
    ``(action (B, C), state)``.
    """

    def __init__(self, cable_names, directions=DIRECTIONS_12, gait_dir=None,
                 max_shortening: float = 25.0, speed_weighted: bool = True):
        gps = [tuned_gait(d, gait_dir) for d in directions]
        lengths = np.array([cycle_length(g) for g in gps])
        table = np.zeros((len(gps), lengths.max(), len(cable_names)), np.float32)
        for i, g in enumerate(gps):
            table[i, :lengths[i]] = gait_commands(cable_names, int(lengths[i]), g)
        self.directions = tuple(float(d) for d in directions)
        self.gaits = gps
        self.max_shortening = float(max_shortening)
        self.lengths = lengths.astype(np.int32)
        self.table = table
        self.headings = measured_headings(directions, gait_dir).astype(np.float32)
        speeds = measured_speeds(directions, gait_dir)
        if not speed_weighted or not np.isfinite(speeds).all():
            speeds = np.ones(len(gps))
        self.speeds = speeds.astype(np.float32)

    def init(self, batch: int) -> dict:
        z = np.zeros(batch, np.int32)
        return {"gait": z, "phase": z}

    def choose(self, obs):
        """Index (B,) of the gait with the largest speed · cos(goal bearing − heading), the
        bearing in the robot frame."""
        d = obs[..., 6:8] - obs[..., 0:2]
        rel = jnp.arctan2(d[..., 1], d[..., 0]) - obs[..., 5]
        gain = jnp.asarray(self.speeds) * jnp.cos(rel[..., None] - jnp.asarray(self.headings))
        return jnp.argmax(gain, axis=-1)

    def commands(self, state: dict, obs):
        """This step's cable shortenings (…, C) mm and the next controller state."""
        phase = state["phase"]
        gait = jnp.where(phase == 0, self.choose(obs), state["gait"]).astype(jnp.int32)
        u = jnp.asarray(self.table)[gait, phase]
        nxt = (phase + 1) % jnp.asarray(self.lengths)[gait]
        return u, {"gait": gait, "phase": nxt.astype(jnp.int32)}

    def apply(self, state: dict, obs):
        """The same as an env action in [−1, 1] (absolute mode) and the next state."""
        u, nxt = self.commands(state, obs)
        return u / (0.5 * self.max_shortening) - 1.0, nxt
