"""Batched grid world: B episodes stepped together in numpy, with auto-reset and curriculum.

Layouts for new episodes come from one seed stream in order (index 0, 1, 2, ...), so a run is
reproducible from (seed, stream, num_envs). ``load_layouts`` instead plays a fixed set of
layouts once each (evaluation).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from services.grid import env as E


@dataclass
class EpisodeStats:
    total_reward: float
    steps: int
    collisions: int
    success_rate: float  # fraction of the four drones at their goals
    all_arrived: bool
    timeout: bool
    avg_distance: float  # mean final Euclidean distance to goal
    n_obstacles: int
    layout_index: int


@dataclass
class VecGridEnv:
    num_envs: int
    seed: int = 0
    stream: int = E.TRAIN_STREAM
    curriculum: E.Curriculum = field(default_factory=E.Curriculum)
    reward: E.RewardConfig = field(default_factory=E.RewardConfig)
    max_steps: int = E.MAX_STEPS
    extra_obs: bool = True
    autoreset: bool = True

    def __post_init__(self) -> None:
        if self.num_envs < 1:
            raise ValueError("num_envs must be >= 1")
        self.episodes_done = 0
        self.next_layout = 0
        self.state: E.GridState | None = None
        self.obs: np.ndarray | None = None
        self.layout_index = np.zeros(self.num_envs, dtype=np.int64)
        self.n_obstacles = np.zeros(self.num_envs, dtype=np.int64)
        self.ep_reward = np.zeros(self.num_envs)
        self.finished = np.zeros(self.num_envs, dtype=bool)

    # ------------------------------------------------------------------ resets
    def _draw(self, k: int) -> tuple[np.ndarray, np.ndarray, np.ndarray, int]:
        idx = np.arange(self.next_layout, self.next_layout + k)
        self.next_layout += k
        n = self.curriculum.n_obstacles(self.episodes_done)
        obstacles, dist = E.make_layouts(n, self.seed, self.stream, idx)
        return obstacles, dist, idx, n

    def reset(self) -> np.ndarray:
        obstacles, dist, idx, n = self._draw(self.num_envs)
        self.state = E.initial_state(obstacles, dist)
        self.layout_index[:] = idx
        self.n_obstacles[:] = n
        self.ep_reward[:] = 0.0
        self.finished[:] = False
        self.obs = E.observe(self.state, self.extra_obs)
        return self.obs

    def load_layouts(self, obstacles: np.ndarray, dist: np.ndarray, indices=None) -> np.ndarray:
        """Play exactly these layouts (one per env), no auto-reset."""
        if obstacles.shape[0] != self.num_envs:
            raise ValueError("need one layout per env")
        self.autoreset = False
        self.state = E.initial_state(obstacles, dist)
        self.layout_index[:] = np.arange(self.num_envs) if indices is None else indices
        self.n_obstacles[:] = obstacles.reshape(self.num_envs, -1).sum(1)
        self.ep_reward[:] = 0.0
        self.finished[:] = False
        self.obs = E.observe(self.state, self.extra_obs)
        return self.obs

    # ------------------------------------------------------------------ step
    def step(self, actions: np.ndarray):
        """Step all unfinished envs. Returns (next_obs, outcome, finished_episodes).

        ``next_obs`` is the observation after the step and BEFORE any auto-reset (what a
        replay transition needs); ``self.obs`` holds the observation to act on next.
        """
        s = self.state
        assert s is not None, "call reset() first"
        acts = np.asarray(actions).reshape(self.num_envs, E.N_DRONES)
        if self.finished.any():  # without auto-reset, finished episodes stay frozen
            s.active[self.finished] = False
        out = E.step_rules(s, acts, self.reward, self.max_steps)
        out.done &= ~self.finished
        self.ep_reward += out.rewards.sum(1)
        next_obs = E.observe(s, self.extra_obs)
        episodes = []
        done_rows = np.nonzero(out.done)[0]
        for i in done_rows:
            arrived = s.arrived[i]
            episodes.append(
                EpisodeStats(
                    total_reward=float(self.ep_reward[i]),
                    steps=int(s.t[i]),
                    collisions=int(s.collided[i].sum()),
                    success_rate=float(arrived.mean()),
                    all_arrived=bool(arrived.all()),
                    timeout=bool(s.active[i].any()),
                    avg_distance=float(E.goal_distance(s.pos[i]).mean()),
                    n_obstacles=int(self.n_obstacles[i]),
                    layout_index=int(self.layout_index[i]),
                )
            )
        self.episodes_done += len(done_rows)
        if self.autoreset and done_rows.size:
            obstacles, dist, idx, n = self._draw(done_rows.size)
            E.reset_rows(s, done_rows, obstacles, dist)
            self.layout_index[done_rows] = idx
            self.n_obstacles[done_rows] = n
            self.ep_reward[done_rows] = 0.0
            self.obs = next_obs.copy()
            self.obs[done_rows] = E.observe(s, self.extra_obs, rows=done_rows)
        else:
            self.finished |= out.done
            self.obs = next_obs
        return next_obs, out, episodes

    @property
    def all_finished(self) -> bool:
        return bool(self.finished.all())
