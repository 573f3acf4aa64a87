"""PettingZoo ParallelEnv over the same rules (a batch of one episode)."""

from __future__ import annotations

import functools

import numpy as np
from gymnasium import spaces
from pettingzoo import ParallelEnv

from services.grid import env as E


class GridParallelEnv(ParallelEnv):
    """Four drones; agents leave ``self.agents`` when they arrive, collide or time out.

    ``reset(seed=s)`` restarts the layout sequence of (s, stream); every further reset takes
    the next layout. ``options={"n_obstacles": k}`` sets the obstacle count (default 20).
    """

    metadata = {"name": "skylane_grid_v0", "render_modes": ["rgb_array"], "is_parallelizable": True}

    def __init__(self, n_obstacles: int = 20, stream: int = E.TRAIN_STREAM, extra_obs: bool = True,
                 max_steps: int = E.MAX_STEPS, reward: E.RewardConfig = E.RewardConfig(),
                 render_mode: str | None = None):
        self.possible_agents = [f"drone_{i}" for i in range(E.N_DRONES)]
        self.agents: list[str] = []
        self.n_obstacles, self.stream, self.extra_obs = n_obstacles, stream, extra_obs
        self.max_steps, self.reward, self.render_mode = max_steps, reward, render_mode
        self._seed, self._index = 0, 0
        self.state: E.GridState | None = None
        self.trails: list[list[tuple[int, int]]] = []

    @functools.lru_cache(maxsize=None)
    def observation_space(self, agent: str) -> spaces.Box:
        # cumulative travel / TRAVEL_NORM grows by at most 1 / TRAVEL_NORM per step of this env
        high = max(self.max_steps, E.MAX_STEPS) / E.TRAVEL_NORM
        return spaces.Box(-1.0, high, shape=(E.OBS_DIM,), dtype=np.float32)

    @functools.lru_cache(maxsize=None)
    def action_space(self, agent: str) -> spaces.Discrete:
        return spaces.Discrete(E.N_ACTIONS)

    def _obs(self) -> dict:
        o = E.observe(self.state, self.extra_obs)[0]
        return {a: o[int(a.split("_")[1])] for a in self.agents}

    def reset(self, seed: int | None = None, options: dict | None = None):
        if seed is not None:
            self._seed, self._index = int(seed), 0
        n = (options or {}).get("n_obstacles", self.n_obstacles)
        obstacles, dist = E.make_layouts(n, self._seed, self.stream, [self._index])
        self.layout = (self._seed, self.stream, self._index)
        self._index += 1
        self.state = E.initial_state(obstacles, dist)
        self.agents = list(self.possible_agents)
        self.trails = [[tuple(p)] for p in self.state.pos[0].tolist()]
        return self._obs(), {a: {} for a in self.agents}

    def step(self, actions: dict):
        acts = np.full((1, E.N_DRONES), E.STAY, dtype=np.int64)
        for a, act in actions.items():
            acts[0, int(a.split("_")[1])] = int(act)
        out = E.step_rules(self.state, acts, self.reward, self.max_steps)
        for i, p in enumerate(self.state.pos[0].tolist()):
            if out.was_active[0, i]:
                self.trails[i].append(tuple(p))
        idx = {a: int(a.split("_")[1]) for a in self.agents}
        obs = self._obs()
        rewards = {a: float(out.rewards[0, i]) for a, i in idx.items()}
        terms = {a: bool(out.terminated[0, i]) for a, i in idx.items()}
        truncs = {a: bool(out.truncated[0, i]) for a, i in idx.items()}
        infos = {a: {"arrived": bool(out.arrived[0, i]), "collided": bool(out.collided[0, i])}
                 for a, i in idx.items()}
        self.agents = [a for a in self.agents if not (terms[a] or truncs[a])]
        return obs, rewards, terms, truncs, infos

    def render(self):
        from services.grid.viewer import render_frame
        return render_frame(self.state, 0, self.trails)

    def close(self):
        pass
