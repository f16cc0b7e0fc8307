"""Lab data as it comes: motion-capture marker tracks and logged cable commands, each on its own
clock, read into an :class:`~tripod.sysid.data.Experiment`; and a generator of such data from a
simulation with known parameters (for validation).

A lab experiment is a folder (or any paths) with three files:

* ``setup.json``: ``scene``, ``mesh`` (optional), ``cable_mode`` (``displacement`` or
  ``force``), ``dt`` (the simulator's step, s; default 0.01), ``gravity`` (mm/s², default
  straight down), ``marker_noise`` (mm), ``markers``: ``{name: [x, y, z]}`` — each tracked
  marker's position on the undeformed robot (mm, robot frame), ``tracks`` and ``commands``:
  the two CSV files (paths relative to the setup file); optional ``cables`` (the command
  columns to use, default all), ``duration`` (s; default: to the last marker sample or one
  step past the last logged command, whichever is later) and ``friction_model`` (the tripod
  floor's, default ``projected``).
* the tracks, long format as motion-capture software exports it: header ``time, marker, x,
  y, z`` (s, name, mm in the camera's frame); one row per marker and frame; an occluded
  sample is a missing row or empty / ``nan`` coordinates. Any frame rate, need not be
  uniform.
* the commands, as the controller logged them: header ``time, <cable>, <cable>, …`` (s; mm, or
  mN in force mode), any rate. A digital controller holds each command until the next, so
  they are resampled zero-order-hold onto the simulator's steps.

Both clocks start at the command log's 0; a constant offset between them is the fit's
``time_shift`` and the camera pose is ``frame_rotation`` / ``frame_translation`` (see
:data:`tripod.sysid.model.NUISANCE`); the loaded experiment keeps the marker samples at their
own times and the fit interpolates the simulation to them.
"""

from __future__ import annotations

import csv
import json
import math
from pathlib import Path

import numpy as np

from tripod.sysid.data import CABLE_MODES, DataError, Experiment, load_experiment
from tripod.sysid.model import build_model, generate, read_markers, rotation_np

SETUP_KEYS = ("scene", "cable_mode", "markers", "tracks", "commands")


def _read_rows(path: Path) -> tuple[list, list]:
    if not path.exists():
        raise DataError(f"file not found: {path}")
    with open(path, newline="") as f:
        rows = [r for r in csv.reader(f) if r and any(c.strip() for c in r)]
    if len(rows) < 2:
        raise DataError(f"{path.name} has no data rows")
    return [c.strip().lower() for c in rows[0]], rows[1:]


def _number(v: str, path: Path, line: int) -> float:
    v = v.strip()
    if v == "" or v.lower() == "nan":
        return math.nan
    try:
        return float(v)
    except ValueError:
        raise DataError(f"{path.name} line {line}: not a number: {v!r}") from None


def read_tracks(path: str | Path, names) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """``(times (S,), markers (S, M, 3), valid (S, M))`` of a long-format track file, markers
    in the order of ``names``; a missing sample is invalid (its position set to 0)."""
    path = Path(path)
    header, rows = _read_rows(path)
    need = ("time", "marker", "x", "y", "z")
    if [c for c in need if c not in header]:
        raise DataError(f"{path.name}: the header must have columns {list(need)}, got {header}")
    col = {c: header.index(c) for c in need}
    index = {n: i for i, n in enumerate(names)}
    times, who, xyz = [], [], []
    unknown = set()
    for ln, r in enumerate(rows, start=2):
        if len(r) < len(header):
            r = r + [""] * (len(header) - len(r))
        name = r[col["marker"]].strip()
        if name not in index:
            unknown.add(name)
            continue
        t = _number(r[col["time"]], path, ln)
        if not math.isfinite(t):
            raise DataError(f"{path.name} line {ln}: missing time")
        times.append(t)
        who.append(index[name])
        xyz.append([_number(r[col[a]], path, ln) for a in "xyz"])
    if unknown:
        raise DataError(f"{path.name}: markers {sorted(unknown)} are not in the setup's markers "
                        f"{list(names)}")
    if not times:
        raise DataError(f"{path.name}: no samples of the setup's markers")
    t_all = np.round(np.asarray(times), 9)
    frames, inv = np.unique(t_all, return_inverse=True)
    markers = np.zeros((len(frames), len(names), 3))
    valid = np.zeros((len(frames), len(names)), bool)
    xyz = np.asarray(xyz, float)
    ok = np.all(np.isfinite(xyz), axis=1)
    markers[inv[ok], np.asarray(who)[ok]] = xyz[ok]
    valid[inv[ok], np.asarray(who)[ok]] = True
    return frames, markers, valid


def read_command_log(path: str | Path) -> tuple[list, np.ndarray, list]:
    """``(header, times (K,), rows)`` of a command log (a ``time`` column and one per cable),
    the times checked: numeric, not decreasing, from t = 0."""
    path = Path(path)
    header, rows = _read_rows(path)
    if "time" not in header:
        raise DataError(f"{path.name}: the header needs a 'time' column, got {header}")
    it = header.index("time")
    t = np.array([_number(r[it], path, ln) for ln, r in enumerate(rows, start=2)])
    if not np.all(np.isfinite(t)):
        raise DataError(f"{path.name}: missing or non-numeric time values")
    if np.any(np.diff(t) < 0):
        raise DataError(f"{path.name}: times must not decrease")
    if t[0] > 1e-9:
        raise DataError(f"{path.name}: the log starts at {t[0]:g} s; the commands before it are "
                        f"unknown (log from t = 0)")
    return header, t, rows


def read_commands(path: str | Path, cables, dt: float, steps: int, log=None) -> np.ndarray:
    """Commands (steps, C) on the simulator's steps: step k (from k·dt to (k+1)·dt) applies the
    last logged command at or before k·dt. ``log``: the file already read by
    :func:`read_command_log`."""
    path = Path(path)
    header, t, rows = read_command_log(path) if log is None else log
    missing = [c for c in cables if c.lower() not in header]
    if missing:
        raise DataError(f"{path.name}: no column for cables {missing}")
    idx = [header.index(c.lower()) for c in cables]
    vals = np.array([[_number(r[i], path, ln) for i in idx] for ln, r in enumerate(rows, 2)])
    if not np.all(np.isfinite(vals)):
        raise DataError(f"{path.name}: missing or non-numeric command values")
    k = np.searchsorted(t, np.arange(steps) * dt + 1e-9, side="right") - 1
    return vals[k]


def load_lab(setup: str | Path) -> Experiment:
    """Read a lab experiment (see the module docstring) into an :class:`Experiment`."""
    setup = Path(setup)
    if not setup.exists():
        raise DataError(f"setup file not found: {setup}")
    try:
        s = json.loads(setup.read_text())
    except json.JSONDecodeError as err:
        raise DataError(f"{setup.name}: not JSON ({err})") from None
    if not isinstance(s, dict):
        raise DataError(f"{setup.name}: a setup is a JSON object")
    missing = [k for k in SETUP_KEYS if k not in s]
    if missing:
        raise DataError(f"{setup.name}: setup lacks {missing}")
    if s["cable_mode"] not in CABLE_MODES:
        raise DataError(f"{setup.name}: cable_mode must be one of {list(CABLE_MODES)}")
    if not isinstance(s["markers"], dict) or not s["markers"]:
        raise DataError(f"{setup.name}: markers must map names to rest positions [x, y, z]")
    names = list(s["markers"])
    rest = np.asarray([s["markers"][n] for n in names], float)
    dt = float(s.get("dt", 0.01))
    times, markers, valid = read_tracks(setup.parent / s["tracks"], names)
    cables = s.get("cables")
    log = read_command_log(setup.parent / s["commands"])
    header, t_cmd, _ = log
    if cables is None:
        cables = [c for c in header if c != "time"]
    if "duration" in s:
        steps = int(round(float(s["duration"]) / dt))
    else:  # to the last marker sample or past the last logged command, whichever is later
        steps = max(int(math.ceil(times[-1] / dt - 1e-9)), int(t_cmd[-1] / dt + 1e-9) + 1)
    if steps < 1:
        raise DataError(f"{setup.name}: the experiment is shorter than one step of {dt} s")
    commands = read_commands(setup.parent / s["commands"], cables, dt, steps, log)
    return Experiment(scene=s["scene"], mesh=s.get("mesh", f"{s['scene']}_coarse"),
                      kind="dynamic", cable_names=tuple(cables), commands=commands,
                      markers=markers, marker_rest=rest, dt=dt, cable_mode=s["cable_mode"],
                      gravity=tuple(float(g) for g in s.get("gravity", (0.0, 0.0, -9810.0))),
                      marker_noise=float(s.get("marker_noise", 0.5)), truth=s.get("truth"),
                      friction_model=s.get("friction_model", "projected"),
                      marker_times=times, marker_valid=valid)


def read_data(path: str | Path) -> Experiment:
    """Any experiment file: ``.npz`` / ``.csv`` (:func:`~tripod.sysid.data.load_experiment`),
    a lab setup ``.json`` or a folder holding ``setup.json`` (:func:`load_lab`)."""
    path = Path(path)
    if path.is_dir():
        path = path / "setup.json"
    if path.suffix == ".json":
        return load_lab(path)
    return load_experiment(path)


def generate_lab(folder: str | Path, scene: str = "leg", truth: dict | None = None, *,
                 commands: np.ndarray | None = None, rows: int = 200, noise: float = 0.5,
                 rate: float = 120.0, rotation=(0.0, 0.0, 0.0), translation=(0.0, 0.0, 0.0),
                 time_offset: float = 0.0, dropout: float = 0.0,
                 command_rate: float | None = None, marker_error=None, seed: int = 0,
                 **generate_kw) -> Path:
    """Simulate a dynamic experiment with known parameters and write it as lab files.

    The markers (noise-free, after every simulator step, and the reset state at t = 0) are
    interpolated linearly to a ``rate`` Hz camera, moved into a camera frame (rotation vector,
    rad; translation, mm), on a clock ``time_offset`` s behind the commands (a sample at camera
    time t shows the body at command time t + time_offset), a ``dropout`` fraction of samples
    left out, with Gaussian noise ``noise`` (mm); the commands are logged at ``command_rate``
    Hz (default: every step). ``marker_error``: a placement error, the markers' true
    attachment points minus the positions the setup states ((M, 3) mm; or a number, the 1σ of
    random errors), which a fit can take as ``marker_offsets``. ``generate_kw`` go to
    :func:`~tripod.sysid.model.generate` (mesh, cable_mode, gravity, dt, markers, material,
    …). The truth, the frame, the clock offset and the placement errors are written into the
    setup (for reports; the fit never reads them). Returns the setup path.
    """
    exp = generate(scene, "dynamic", truth, rows=rows, noise=noise, seed=seed,
                   commands=commands, with_tensions=False, add_noise=False, **generate_kw)
    model = build_model(exp, cg_iters=generate_kw.get("cg_iters", 32),
                        material=generate_kw.get("material", "corotational"),
                        dtype=generate_kw.get("dtype"))
    first = np.asarray(read_markers(model, model.reset.x), float)
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed + 7)
    names = [f"m{k}" for k in range(exp.marker_rest.shape[0])]
    end = exp.n_rows * exp.dt
    t_sim = np.arange(exp.n_rows + 1) * exp.dt
    grid = np.concatenate([first[None], exp.markers])
    cam_t = np.arange(0.0, end + 1e-12, 1.0 / rate)
    cam_t = cam_t[(cam_t + time_offset >= 0) & (cam_t + time_offset <= end)]
    R = rotation_np(rotation)
    x = np.stack([np.stack([np.interp(cam_t + time_offset, t_sim, grid[:, m, d])
                            for d in range(3)], -1) for m in range(len(names))], 1)
    x = x @ R.T + np.asarray(translation, float)
    x = x + rng.normal(0.0, noise, x.shape)
    keep = rng.random(x.shape[:2]) >= dropout
    rows_out = [[f"{t:.6f}", n, *(f"{v:.4f}" for v in x[i, m])]
                for i, t in enumerate(cam_t) for m, n in enumerate(names) if keep[i, m]]
    with open(folder / "tracks.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time", "marker", "x", "y", "z"])
        w.writerows(rows_out)
    step = 1 if command_rate is None else max(1, int(round(1.0 / (command_rate * exp.dt))))
    if step > 1 and commands is None:
        raise DataError("a command log slower than the step needs commands that hold for it")
    with open(folder / "commands.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(["time", *exp.cable_names])
        for k in range(0, exp.n_rows, step):
            w.writerow([f"{k * exp.dt:.6f}", *(f"{v:.6g}" for v in exp.commands[k])])
    truth_out = dict(exp.truth or {})
    truth_out.update(frame_rotation=list(map(float, rotation)),
                     frame_translation=list(map(float, translation)), time_shift=time_offset)
    stated = exp.marker_rest
    if marker_error is not None:
        err = np.asarray(marker_error, float)
        err = (np.random.default_rng(seed + 11).normal(0.0, float(err), stated.shape)
               if err.ndim == 0 else np.broadcast_to(err, stated.shape))
        stated = stated - err
        truth_out["marker_offsets"] = err.tolist()
    setup = dict(scene=exp.scene, mesh=exp.mesh, cable_mode=exp.cable_mode, dt=exp.dt,
                 gravity=list(exp.gravity), marker_noise=noise,
                 friction_model=exp.friction_model,
                 markers={n: stated[m].tolist() for m, n in enumerate(names)},
                 cables=list(exp.cable_names), duration=end, tracks="tracks.csv",
                 commands="commands.csv", truth=truth_out)
    path = folder / "setup.json"
    path.write_text(json.dumps(setup, indent=1))
    return path
