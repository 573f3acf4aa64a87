"""The viewer renders headless."""

import os

import numpy as np

os.environ["SDL_VIDEODRIVER"] = "dummy"

from services.grid import env as E  # noqa: E402
from services.grid.viewer import CELL, GREY, MARGIN, frame_size, render_frame, view_episode  # noqa: E402


def test_render_one_frame_headless():
    obstacles, dist = E.make_layouts(20, 0, E.EVAL_STREAM, [0])
    state = E.initial_state(obstacles, dist)
    state.collided[0, 1] = True  # drone 1 shown in grey
    frame = render_frame(state, 0)
    assert frame.shape == (*frame_size()[::-1], 3) and frame.dtype == np.uint8
    r, c = E.STARTS[1]
    centre = frame[MARGIN + r * CELL + CELL // 2, MARGIN + c * CELL + CELL // 2]
    assert tuple(centre) == GREY
    r, c = np.argwhere(obstacles[0])[0]
    assert tuple(frame[MARGIN + r * CELL + CELL // 2, MARGIN + c * CELL + CELL // 2]) == (45, 45, 55)


def test_view_planner_episode_to_gif(tmp_path):
    gif = tmp_path / "ep.gif"
    res = view_episode(None, seed=0, index=1, headless=True, gif=str(gif))
    assert gif.stat().st_size > 0 and res.frames == res.steps + 1 and res.success_rate == 1.0


def test_gif_frame_duration_follows_fps(tmp_path):
    from PIL import Image

    gif = tmp_path / "ep.gif"
    view_episode(None, seed=0, index=1, headless=True, gif=str(gif), fps=4)
    with Image.open(gif) as im:
        durations = []
        for k in range(1, min(im.n_frames, 4)):  # frame 0 may carry no duration field
            im.seek(k)
            durations.append(im.info.get("duration"))
    assert durations and all(d == 250 for d in durations)
