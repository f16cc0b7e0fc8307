"""Animations of the robot: the deformed surface in perspective over the floor, the goal or the
path, and the platform's trace, written as an animated GIF (``python -m tripod.eval --video``,
``python -m tripod.sim --video``).

Frames are drawn with matplotlib's 3-D axes (the floor first, then the path marks, then the
boundary triangles depth-sorted and lit from a fixed direction) and written with Pillow, which
matplotlib already depends on: no video codec is needed. A frame costs ~0.1 s for the coarse
robot on a CPU.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.animation import FuncAnimation, PillowWriter
from mpl_toolkits.mplot3d.art3d import Poly3DCollection

from tripod.fem.mesh import boundary_faces

_LIGHT = np.array([0.3, -0.5, 0.8]) / np.linalg.norm([0.3, -0.5, 0.8])


def _shade(tri: np.ndarray) -> np.ndarray:
    """RGBA per triangle (F, 3, 3) → (F, 4): a blue lit by :data:`_LIGHT` (two-sided)."""
    n = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)
    lum = 0.35 + 0.65 * np.abs(n @ _LIGHT)
    base = np.array([0.25, 0.5, 0.85])
    return np.concatenate([lum[:, None] * base, np.ones((len(tri), 1))], 1)


def write_walk_gif(path: str | Path, tets, frames, times, *, floor_level: float | None = None,
                   goals=None, goal_index=None, polyline=None, trace=None, fps: int = 10,
                   title: str = "", view=(22.0, -60.0)) -> Path:
    """Write an animated GIF of a moving body.

    Args:
      path: output ``.gif``.
      tets: (E, 4) connectivity (the boundary triangles are drawn).
      frames: (F, N, 3) node positions (mm) per frame; times: (F,) their times (s).
      floor_level: z of the floor plane (mm), drawn as a grid; None: no floor.
      goals: (G, 2) goal positions (mm) and ``goal_index`` (F,) the goal shown in each frame
        (drawn as a red marker with the 20 mm success circle), or None.
      polyline: (K, 2) path to follow (mm), or None. trace: (F, 3) platform position per frame
        (its trace up to the current frame is drawn), or None.
      fps: frames per second of the GIF. view: (elevation, azimuth) of the camera (deg).

    Returns the path written.
    """
    frames = np.asarray(frames, float)
    if frames.ndim != 3 or frames.shape[-1] != 3 or not len(frames):
        raise ValueError(f"frames must be (F, N, 3) with F >= 1, got {frames.shape}")
    if not np.all(np.isfinite(frames)):
        raise ValueError("frames contain NaN or inf (the simulation diverged)")
    faces = boundary_faces(np.asarray(tets))
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    lo, hi = frames.min((0, 1)), frames.max((0, 1))
    pts = [lo[:2], hi[:2]]
    for extra in (goals, polyline, None if trace is None else np.asarray(trace)[:, :2]):
        if extra is not None and len(extra):
            pts += [np.min(extra, 0), np.max(extra, 0)]
    xy_lo, xy_hi = np.min(pts, 0) - 30.0, np.max(pts, 0) + 30.0
    half = 0.5 * float(np.max(xy_hi - xy_lo))
    mid = 0.5 * (xy_lo + xy_hi)
    z0 = floor_level if floor_level is not None else lo[2]
    fig = plt.figure(figsize=(6, 5))
    ax = fig.add_subplot(projection="3d", computed_zorder=False)  # floor, marks, then the body

    def draw(k):
        ax.cla()
        ax.set_xlim(mid[0] - half, mid[0] + half)
        ax.set_ylim(mid[1] - half, mid[1] + half)
        ax.set_zlim(z0, z0 + max(2 * half, hi[2] - z0))
        ax.set_box_aspect((1, 1, 1))
        ax.view_init(*view)
        ax.set(xlabel="x (mm)", ylabel="y (mm)", zlabel="z (mm)")
        ax.set_title(f"{title}  t = {times[k]:.2f} s".strip(), fontsize=10)
        ax.grid(False)
        for axis in (ax.xaxis, ax.yaxis, ax.zaxis):
            axis.pane.set_visible(False)
        if floor_level is not None:
            sq = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half + mid
            ax.add_collection3d(Poly3DCollection([np.c_[sq, np.full(4, z0)]],
                                                 facecolors=(0.86, 0.83, 0.76, 1.0),
                                                 edgecolors="none", zorder=0))
            for c in np.linspace(-half, half, 9):
                ax.plot([mid[0] + c] * 2, [mid[1] - half, mid[1] + half], [z0, z0],
                        color="0.55", lw=0.5)
                ax.plot([mid[0] - half, mid[0] + half], [mid[1] + c] * 2, [z0, z0],
                        color="0.55", lw=0.5)
        if polyline is not None and len(polyline):
            pl = np.asarray(polyline, float)
            ax.plot(pl[:, 0], pl[:, 1], np.full(len(pl), z0), "--", color="tab:orange", lw=1.5)
        if goals is not None and goal_index is not None:
            gx, gy = np.asarray(goals, float)[int(goal_index[k])]
            th = np.linspace(0, 2 * np.pi, 40)
            ax.plot(gx + 20 * np.cos(th), gy + 20 * np.sin(th), np.full(40, z0), color="tab:red",
                    lw=1)
            ax.scatter([gx], [gy], [z0], color="tab:red", s=25)
        if trace is not None:
            tr = np.asarray(trace, float)[: k + 1]
            ax.plot(tr[:, 0], tr[:, 1], np.full(len(tr), z0), color="k", lw=1.2)
        tri = frames[k][faces]
        ax.add_collection3d(Poly3DCollection(tri, facecolors=_shade(tri), edgecolors="none",
                                             zorder=3))
        return ()

    anim = FuncAnimation(fig, draw, frames=len(frames), blit=False)
    anim.save(path, writer=PillowWriter(fps=fps))
    plt.close(fig)
    return path
