"""Experiment data of system identification: what a bench measured (commands, marker tracks,
optionally tensions), its validation, and its files (``.npz`` or ``.csv`` + ``.json``)."""

from __future__ import annotations

import csv
import dataclasses
import json
import zipfile
from pathlib import Path

import numpy as np

from tripod.fem.contact import FRICTION_MODELS

KINDS = ("static", "dynamic")
SCENES = ("leg", "tripod")
CABLE_MODES = {"displacement": "two_sided", "force": "force"}


DATA_VERSION = 1


class DataError(ValueError):
    """A measured-data file or array is malformed (names the problem)."""


# --------------------------------------------------------------------------------------------
# data


@dataclasses.dataclass(frozen=True)
class Experiment:
    """Measured data of one bench experiment (host arrays).

    Attributes:
      scene: ``"leg"`` or ``"tripod"``; mesh: mesh name or path of that scene.
      kind: ``"static"`` or ``"dynamic"`` (see the module docstring).
      cable_names: (C,) names of the commanded cables, in column order.
      commands: (T, C) cable shortenings (mm) in ``displacement`` mode, tensions (mN) in
        ``force`` mode.
      markers: (T, M, 3) measured marker positions (mm).
      marker_rest: (M, 3) marker positions in the undeformed mesh (mm); each is embedded in
        the element that contains it (barycentric), so any body point can be a marker.
      tensions: (T, C) measured cable tensions (mN) or None.
      dt: time step (s). ramp_steps, hold_steps: per-row schedule of static experiments.
      cable_mode: ``"displacement"`` (SOFA's exact length) or ``"force"``.
      gravity: (3,) gravity of the experiment (mm/s²), e.g. tilted for a tilt-table slide.
      marker_noise: measurement noise of the markers (mm); tension_noise: of tensions (mN;
        default 2 N — the leg's tensions reach ~600 N at 20 mm shortening).
      truth: parameters the data was generated with (synthetic data only; never used by the
        fit, kept for reports).
      touchdown_slip_speed: the tripod floor's ``Floor.touchdown_slip_speed`` (mm/s) for this
        experiment; it only affects the ``"lagged"`` friction model. (With that model and
        None, feet nodes that lift and land again re-stick, and a tripod on a 25° tilt at
        μ = 0.1 slid 8 mm in 1 s instead of 1,600; with 20 mm/s it slid at
        g (sin θ − μ cos θ) to 0.1 %. The default projected model needs no such setting.)
      friction_model: the tripod floor's friction model (``Floor.friction_model``) the data is
        simulated with: ``"projected"`` (the scene default) or ``"smooth"`` (one solve per
        step, regularised Coulomb friction); the cables' force limit follows it
        (:func:`tripod.robot.scenes.robot_config`). The leg scene has no floor and ignores it.
      marker_times: (S,) times (s, on the command clock, 0 = the start) at which the marker
        samples were taken, for data whose frame rate differs from the simulator's step
        (motion capture); the simulated markers are interpolated linearly to these times
        (shifted by a fitted ``time_shift``). None: one sample per row, after each step
        (dynamic) or at each equilibrium (static). Dynamic experiments only.
      marker_valid: (S, M) bool, False where a sample is missing (an occluded marker); the
        markers there are placeholders (finite, ignored). None: every sample is valid.
      initial_velocity: (3,) velocity (mm/s) given to every node at the start (a push), with
        the contact state cleared so the feet start sliding; None: start from rest. A slide
        that starts from rest breaks loose at a step that jumps with μ (the loss is then
        rough, 0.5 → 27 between μ = 0.30 and 0.31); a pushed robot slides from the first
        step and the loss is smooth in μ.
    """

    scene: str
    mesh: str
    kind: str
    cable_names: tuple
    commands: np.ndarray
    markers: np.ndarray
    marker_rest: np.ndarray
    tensions: np.ndarray | None = None
    dt: float = 0.01
    ramp_steps: int = 5
    hold_steps: int = 20
    cable_mode: str = "displacement"
    gravity: tuple = (0.0, 0.0, -9810.0)
    marker_noise: float = 0.5
    tension_noise: float = 2000.0
    truth: dict | None = None
    touchdown_slip_speed: float | None = 20.0
    friction_model: str = "projected"
    initial_velocity: tuple | None = None
    marker_times: np.ndarray | None = None
    marker_valid: np.ndarray | None = None

    def __post_init__(self):
        validate_experiment(self)

    @property
    def n_rows(self) -> int:
        return int(self.commands.shape[0])

    @property
    def n_samples(self) -> int:
        """Marker samples: rows, or the motion-capture frames of ``marker_times``."""
        return int(self.markers.shape[0])

    @property
    def n_valid(self) -> int:
        """Valid marker samples (marker × frame)."""
        if self.marker_valid is None:
            return int(self.markers.shape[0] * self.markers.shape[1])
        return int(np.sum(self.marker_valid))

    def meta(self) -> dict:
        keys = ("scene", "mesh", "kind", "dt", "ramp_steps", "hold_steps", "cable_mode",
                "marker_noise", "tension_noise", "touchdown_slip_speed", "friction_model")
        out = {k: getattr(self, k) for k in keys}
        out.update(version=DATA_VERSION, cable_names=list(self.cable_names),
                   initial_velocity=None if self.initial_velocity is None
                   else list(self.initial_velocity),
                   gravity=list(self.gravity), marker_rest=self.marker_rest.tolist(),
                   truth=self.truth)
        return out


def validate_experiment(e: Experiment) -> None:
    """Raise :class:`DataError` naming the first problem of an experiment."""
    if e.scene not in SCENES:
        raise DataError(f"scene must be one of {SCENES}, got {e.scene!r}")
    if e.kind not in KINDS:
        raise DataError(f"kind must be one of {KINDS}, got {e.kind!r}")
    if e.cable_mode not in CABLE_MODES:
        raise DataError(f"cable_mode must be one of {tuple(CABLE_MODES)}, got {e.cable_mode!r}")
    if e.friction_model not in FRICTION_MODELS:
        raise DataError(f"friction_model must be one of {FRICTION_MODELS}, got "
                        f"{e.friction_model!r}")
    c = np.asarray(e.commands)
    m = np.asarray(e.markers)
    r = np.asarray(e.marker_rest)
    if c.ndim != 2 or c.shape[1] != len(e.cable_names):
        raise DataError(f"commands must be (T, {len(e.cable_names)}) for cables "
                        f"{list(e.cable_names)}, got {c.shape}")
    if c.shape[0] == 0:
        raise DataError("the data has no rows")
    if r.ndim != 2 or r.shape[1] != 3 or r.shape[0] == 0:
        raise DataError(f"marker_rest must be (M, 3) with M ≥ 1, got {r.shape}")
    if e.marker_times is None and m.shape != (c.shape[0], r.shape[0], 3):
        raise DataError(f"markers must be (T, M, 3) = ({c.shape[0]}, {r.shape[0]}, 3) to match "
                        f"{c.shape[0]} command rows and {r.shape[0]} markers, got {m.shape}")
    if e.marker_times is not None:
        _validate_times(e, c, m, r)
    if e.marker_valid is not None:
        v = np.asarray(e.marker_valid)
        if v.shape != m.shape[:2] or v.dtype != bool:
            raise DataError(f"marker_valid must be a bool array of shape {m.shape[:2]}, got "
                            f"{v.dtype} {v.shape}")
        if not v.any():
            raise DataError("every marker sample is marked missing")
    if e.tensions is not None and np.asarray(e.tensions).shape != c.shape:
        raise DataError(f"tensions must have the commands' shape {c.shape}, got "
                        f"{np.asarray(e.tensions).shape}")
    for name, a in (("commands", c), ("markers", m), ("marker_rest", r),
                    ("tensions", e.tensions)):
        if a is not None and not np.all(np.isfinite(a)):
            bad = np.argwhere(~np.isfinite(np.asarray(a)))[0]
            raise DataError(f"{name} contains NaN or inf (first at index {tuple(bad)})")
    if not (e.dt > 0):
        raise DataError(f"dt must be positive, got {e.dt}")
    if e.kind == "static" and (e.ramp_steps < 1 or e.hold_steps < 0):
        raise DataError(f"static experiments need ramp_steps ≥ 1 and hold_steps ≥ 0, got "
                        f"{e.ramp_steps}, {e.hold_steps}")
    if not (e.marker_noise > 0 and e.tension_noise > 0):
        raise DataError("marker_noise and tension_noise must be positive")
    if len(e.gravity) != 3:
        raise DataError(f"gravity must have 3 components, got {e.gravity}")
    if e.initial_velocity is not None and len(e.initial_velocity) != 3:
        raise DataError(f"initial_velocity must have 3 components, got {e.initial_velocity}")


def _validate_times(e: Experiment, c, m, r) -> None:
    t = np.asarray(e.marker_times, float)
    if e.kind != "dynamic":
        raise DataError("marker_times (a separate marker clock) need a dynamic experiment")
    if t.ndim != 1 or t.shape[0] == 0:
        raise DataError(f"marker_times must be (S,) with S ≥ 1, got {t.shape}")
    if m.shape != (t.shape[0], r.shape[0], 3):
        raise DataError(f"markers must be (S, M, 3) = ({t.shape[0]}, {r.shape[0]}, 3) to match "
                        f"{t.shape[0]} marker times and {r.shape[0]} markers, got {m.shape}")
    if not np.all(np.isfinite(t)) or np.any(np.diff(t) <= 0):
        raise DataError("marker_times must be finite and strictly increasing")
    end = c.shape[0] * e.dt
    if t[0] < 0 or t[-1] > end + 1e-9:
        raise DataError(f"marker_times span {t[0]:.4g}..{t[-1]:.4g} s, outside the commands' "
                        f"0..{end:.4g} s ({c.shape[0]} steps of {e.dt} s)")


def save_experiment(e: Experiment, path: str | Path) -> Path:
    """Write an experiment as ``.npz`` (arrays + ``meta`` JSON) or ``.csv`` (+ ``.json``).

    CSV layout: one row per time step / equilibrium, columns ``u_<cable>`` (commands),
    ``m<k>_x, m<k>_y, m<k>_z`` (markers), optionally ``T_<cable>`` (tensions); everything else
    (scene, kind, dt, marker rest positions, …) in the sidecar ``<file>.json``.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if path.suffix == ".npz":
        arrays = dict(commands=e.commands, markers=e.markers, marker_rest=e.marker_rest,
                      meta=np.array(json.dumps(e.meta())))
        for k in ("tensions", "marker_times", "marker_valid"):
            if getattr(e, k) is not None:
                arrays[k] = getattr(e, k)
        np.savez(path, **arrays)
    elif path.suffix == ".csv":
        if e.marker_times is not None or e.marker_valid is not None:
            raise DataError("data on its own marker clock or with missing samples is saved as "
                            ".npz (the wide CSV holds one marker row per command row)")
        cols, data = _csv_columns(e)
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(cols)
            w.writerows(np.round(data, 6).tolist())
        meta = e.meta()
        path.with_suffix(".json").write_text(json.dumps(meta, indent=1))
    else:
        raise DataError(f"data files are .npz or .csv, got {path.name!r}")
    return path


def _csv_columns(e: Experiment):
    cols = [f"u_{c}" for c in e.cable_names]
    blocks = [e.commands]
    for k in range(e.marker_rest.shape[0]):
        cols += [f"m{k}_{a}" for a in "xyz"]
    blocks.append(e.markers.reshape(e.n_rows, -1))
    if e.tensions is not None:
        cols += [f"T_{c}" for c in e.cable_names]
        blocks.append(e.tensions)
    return cols, np.concatenate(blocks, axis=1)


def load_experiment(path: str | Path) -> Experiment:
    """Read an experiment written by :func:`save_experiment` (or by hand in that format)."""
    path = Path(path)
    if not path.exists():
        raise DataError(f"data file not found: {path}")
    try:
        if path.suffix == ".npz":
            with np.load(path, allow_pickle=False) as z:
                if "meta" not in z:
                    raise DataError(f"{path.name}: missing the 'meta' entry (JSON metadata)")
                meta = json.loads(str(z["meta"]))
                for k in ("commands", "markers"):
                    if k not in z:
                        raise DataError(f"{path.name}: missing array {k!r}")
                commands, markers = z["commands"], z["markers"]
                tensions = z["tensions"] if "tensions" in z else None
                extra = {k: z[k] for k in ("marker_times", "marker_valid") if k in z}
                if "marker_rest" in z:
                    meta["marker_rest"] = z["marker_rest"].tolist()
        elif path.suffix == ".csv":
            side = path.with_suffix(".json")
            if not side.exists():
                raise DataError(f"{path.name}: missing its metadata file {side.name}")
            meta = json.loads(side.read_text())
            commands, markers, tensions = _read_csv(path, meta)
            extra = {}
        else:
            raise DataError(f"data files are .npz or .csv, got {path.name!r}")
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, json.JSONDecodeError) as err:
        if isinstance(err, DataError):
            raise
        raise DataError(f"cannot read {path}: {err}") from err
    for k in ("scene", "kind", "cable_names", "marker_rest"):
        if k not in meta:
            raise DataError(f"{path.name}: metadata lacks {k!r}")
    kw = {k: meta[k] for k in ("dt", "ramp_steps", "hold_steps", "cable_mode", "marker_noise",
                                "tension_noise", "truth", "touchdown_slip_speed",
                                "friction_model") if k in meta}
    for k in ("gravity", "initial_velocity"):
        if meta.get(k) is not None:
            kw[k] = tuple(float(g) for g in meta[k])
    return Experiment(scene=meta["scene"], mesh=meta.get("mesh", f"{meta['scene']}_coarse"),
                      kind=meta["kind"], cable_names=tuple(meta["cable_names"]),
                      commands=np.asarray(commands, float), markers=np.asarray(markers, float),
                      marker_rest=np.asarray(meta["marker_rest"], float),
                      tensions=None if tensions is None else np.asarray(tensions, float),
                      **extra, **kw)


def _read_csv(path: Path, meta: dict):
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    if not rows:
        raise DataError(f"{path.name} is empty")
    header, body = rows[0], rows[1:]
    names = meta.get("cable_names", [])
    n_markers = len(meta.get("marker_rest", []))
    need = [f"u_{c}" for c in names] + [f"m{k}_{a}" for k in range(n_markers) for a in "xyz"]
    missing = [c for c in need if c not in header]
    if missing:
        raise DataError(f"{path.name}: missing columns {missing}")
    widths = {len(r) for r in body}
    if widths - {len(header)}:
        raise DataError(f"{path.name}: rows have {sorted(widths)} fields, the header "
                        f"{len(header)}")
    try:
        data = np.array([[float(v) for v in r] for r in body]).reshape(len(body), len(header))
    except ValueError as err:
        raise DataError(f"{path.name}: non-numeric value ({err})") from None
    col = {c: i for i, c in enumerate(header)}
    commands = data[:, [col[f"u_{c}"] for c in names]]
    markers = data[:, [col[f"m{k}_{a}"] for k in range(n_markers) for a in "xyz"]]
    markers = markers.reshape(len(body), n_markers, 3)
    tcols = [f"T_{c}" for c in names]
    tensions = None
    if any(c in col for c in tcols):
        if not all(c in col for c in tcols):
            raise DataError(f"{path.name}: tension columns must cover every cable {tcols}")
        tensions = data[:, [col[c] for c in tcols]]
    return commands, markers, tensions


# --------------------------------------------------------------------------------------------
# simulating an experiment


def default_markers(scene: str) -> np.ndarray:
    """Marker rest positions (M, 3) the generator uses.

    Leg (21): the tip centre, 8 tip-rim points 20 mm off the axis, and rings of 6 surface
    points at 90 mm and 132 mm down (the rings see ν through the section's shape change; 7
    markers gave σ_ν 0.012 on the static experiment, these 21 give 0.0095). Tripod (4): the
    platform top centre and three top points 60 mm out.
    """
    def ring(n, r, z, off=0.0):
        a = np.deg2rad(np.arange(n) * 360.0 / n + off)
        return np.stack([r * np.cos(a), r * np.sin(a), np.full(n, z)], 1)

    if scene == "leg":
        return np.concatenate([[[0.0, 0.0, -175.0]], ring(8, 20.0, -175.0),
                               ring(6, 24.5, -90.0, 30.0), ring(6, 24.5, -132.0)])
    return np.concatenate([[[0.0, 0.0, 44.0]], ring(3, 60.0, 44.0)])
