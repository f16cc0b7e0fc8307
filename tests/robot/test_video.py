"""Animations: one GIF frame per given frame, drawn from the body's deformed surface."""

import numpy as np
import pytest
from PIL import Image

from tripod.fem.mesh import box_mesh
from tripod.robot.video import write_walk_gif


def test_gif_has_every_frame_and_bad_frames_raise(tmp_path):
    m = box_mesh(size=(40.0, 20.0, 20.0), cells=(2, 1, 1))
    frames = np.stack([m.nodes + [3.0 * k, 0.0, 0.0] for k in range(4)])
    path = write_walk_gif(tmp_path / "a.gif", m.tets, frames, np.arange(4) * 0.1,
                          floor_level=0.0, goals=np.array([[60.0, 0.0]]),
                          goal_index=np.zeros(4, int), trace=frames[:, :4].mean(1))
    with Image.open(path) as im:
        assert im.n_frames == 4 and im.size[0] > 100
        im.seek(3)
        assert np.asarray(im.convert("RGB")).std() > 5  # something is drawn
    bad = frames.copy()
    bad[2, 0, 0] = np.nan
    with pytest.raises(ValueError, match="NaN"):
        write_walk_gif(tmp_path / "b.gif", m.tets, bad, np.arange(4) * 0.1)
    with pytest.raises(ValueError, match="frames"):
        write_walk_gif(tmp_path / "c.gif", m.tets, frames[0], np.arange(1))
