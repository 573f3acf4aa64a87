"""Pygame viewer (paper §3.1.5): grid, obstacles, start and goal markers, drones with their
trajectories, collided drones in grey. Runs headless with SDL's dummy video driver and can
write PNG frames or a GIF."""

from __future__ import annotations

import logging
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from services.grid import env as E

log = logging.getLogger(__name__)
CELL = 28
MARGIN = 4
COLOURS = [(220, 60, 60), (60, 120, 220), (40, 170, 80), (230, 150, 30)]
GREY = (140, 140, 140)
OBSTACLE = (45, 45, 55)
BACKGROUND = (245, 245, 240)
GRIDLINE = (210, 210, 205)


def _pygame(headless: bool):
    if headless:
        os.environ["SDL_VIDEODRIVER"] = "dummy"
        os.environ.setdefault("SDL_AUDIODRIVER", "dummy")
    os.environ.setdefault("PYGAME_HIDE_SUPPORT_PROMPT", "1")
    import pygame

    pygame.display.init()
    return pygame


def _centre(cell) -> tuple[int, int]:
    r, c = cell
    return (MARGIN + c * CELL + CELL // 2, MARGIN + r * CELL + CELL // 2)


def draw(surface, state: E.GridState, b: int, trails: list[list[tuple[int, int]]]) -> None:
    import pygame

    surface.fill(BACKGROUND)
    for r in range(E.GRID):
        for c in range(E.GRID):
            rect = pygame.Rect(MARGIN + c * CELL, MARGIN + r * CELL, CELL, CELL)
            if state.obstacles[b, r, c]:
                pygame.draw.rect(surface, OBSTACLE, rect)
            pygame.draw.rect(surface, GRIDLINE, rect, 1)
    for i in range(E.N_DRONES):
        colour = GREY if state.collided[b, i] else COLOURS[i]
        sx, sy = _centre(E.STARTS[i])
        pygame.draw.rect(surface, COLOURS[i], (sx - CELL // 2 + 2, sy - CELL // 2 + 2, CELL - 4, CELL - 4), 2)
        gx, gy = _centre(E.GOALS[i])  # goal: a cross in the drone's colour
        pygame.draw.line(surface, COLOURS[i], (gx - 8, gy - 8), (gx + 8, gy + 8), 3)
        pygame.draw.line(surface, COLOURS[i], (gx - 8, gy + 8), (gx + 8, gy - 8), 3)
        trail = trails[i] if i < len(trails) else []
        if len(trail) > 1:
            pygame.draw.lines(surface, colour, False, [_centre(p) for p in trail], 3)
        centre = _centre(state.pos[b, i])
        pygame.draw.circle(surface, colour, centre, CELL // 2 - 3)
        if state.arrived[b, i]:
            pygame.draw.circle(surface, (255, 255, 255), centre, CELL // 2 - 9)


def frame_size() -> tuple[int, int]:
    side = 2 * MARGIN + E.GRID * CELL
    return side, side


def render_frame(state: E.GridState, b: int = 0, trails=None) -> np.ndarray:
    """One frame of batch row ``b`` as an (H, W, 3) uint8 array (no window needed)."""
    pygame = _pygame(headless=os.environ.get("SDL_VIDEODRIVER", "dummy") == "dummy")
    surface = pygame.Surface(frame_size())
    draw(surface, state, b, trails or [[tuple(p)] for p in state.pos[b].tolist()])
    return np.transpose(pygame.surfarray.array3d(surface), (1, 0, 2)).copy()


@dataclass
class ViewResult:
    steps: int
    success_rate: float
    collisions: int
    frames: int


def view_episode(checkpoint: str | None, seed: int = 0, index: int = 0, headless: bool = False,
                 gif: str | None = None, frames_dir: str | None = None, fps: int = 8) -> ViewResult:
    """Play eval layout (seed, index) with a checkpoint's greedy policy (or the planner if None)."""
    import imageio.v2 as imageio

    from services.grid.evaluate import greedy_policy, load_checkpoint
    from services.grid.planner import planner_policy
    from services.grid.vec_env import VecGridEnv

    obstacles, dist = E.make_layouts(20, seed, E.EVAL_STREAM, [index])
    if checkpoint is None:
        policy, extra = planner_policy(obstacles, dist), True
    else:
        qnet, ckpt = load_checkpoint(checkpoint)
        policy, extra = greedy_policy(qnet), ckpt["extra_obs"]
    env = VecGridEnv(1, extra_obs=extra, autoreset=False)
    env.load_layouts(obstacles, dist)
    trails = [[tuple(p)] for p in env.state.pos[0].tolist()]

    pygame = _pygame(headless)
    try:
        screen = None if headless else pygame.display.set_mode(frame_size())
    except pygame.error as exc:
        raise RuntimeError(f"cannot open a window ({exc}); use --headless with --gif or --frames") from None
    if screen is not None:
        pygame.display.set_caption("skylane grid")
    clock = pygame.time.Clock()
    surface = pygame.Surface(frame_size())
    frames: list[np.ndarray] = []
    if frames_dir:
        Path(frames_dir).mkdir(parents=True, exist_ok=True)

    def emit() -> None:
        draw(surface, env.state, 0, trails)
        arr = np.transpose(pygame.surfarray.array3d(surface), (1, 0, 2)).copy()
        if frames_dir:
            imageio.imwrite(Path(frames_dir) / f"frame_{len(frames):04d}.png", arr)
        frames.append(arr)
        if screen is not None:
            screen.blit(surface, (0, 0))
            pygame.display.flip()
            for event in pygame.event.get():
                if event.type == pygame.QUIT:
                    raise KeyboardInterrupt
            clock.tick(fps)

    emit()
    episode = None
    while not env.all_finished:
        _, out, finished = env.step(policy(env))
        for i, p in enumerate(env.state.pos[0].tolist()):
            if out.was_active[0, i]:
                trails[i].append(tuple(p))
        emit()
        if finished:
            episode = finished[0]
    if gif:
        Path(gif).parent.mkdir(parents=True, exist_ok=True)
        # imageio >= 2.28 writes GIFs with the pillow plugin, whose duration is in milliseconds
        # (1.0 / fps there is a fraction of a millisecond, stored as 0: the --fps was ignored)
        imageio.mimsave(gif, frames, duration=1000.0 / fps, loop=0)
        log.info("wrote %s (%d frames)", gif, len(frames))
    pygame.display.quit()
    return ViewResult(episode.steps, episode.success_rate, episode.collisions, len(frames))
