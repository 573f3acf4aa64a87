"""Replay buffers of single-drone transitions (all drones share one buffer and one network).

``ReplayBuffer`` samples uniformly. ``PrioritizedReplayBuffer`` is proportional prioritised
replay (Schaul et al. 2016), the paper's suggested remedy for forgetting: P(i) ~ p_i^alpha,
importance weights (N P(i))^-beta normalised by their max. Sampling is O(capacity) with
numpy, fine at 100k.
"""

from __future__ import annotations

import numpy as np


class ReplayBuffer:
    def __init__(self, capacity: int, obs_dim: int, seed: int = 0):
        self.capacity = capacity
        self.obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.next_obs = np.zeros((capacity, obs_dim), dtype=np.float32)
        self.actions = np.zeros(capacity, dtype=np.int64)
        self.rewards = np.zeros(capacity, dtype=np.float32)
        self.dones = np.zeros(capacity, dtype=np.float32)
        self.discounts = np.zeros(capacity, dtype=np.float32)  # gamma^m of an m-step transition
        self.pos = 0
        self.size = 0
        self.rng = np.random.default_rng(seed)

    def add(self, obs, actions, rewards, next_obs, dones, discounts=1.0) -> np.ndarray:
        n = len(actions)
        idx = (self.pos + np.arange(n)) % self.capacity
        self.obs[idx] = obs
        self.next_obs[idx] = next_obs
        self.actions[idx] = actions
        self.rewards[idx] = rewards
        self.dones[idx] = dones
        self.discounts[idx] = discounts
        self.pos = int((self.pos + n) % self.capacity)
        self.size = int(min(self.size + n, self.capacity))
        return idx

    def _batch(self, idx, weights):
        return dict(
            obs=self.obs[idx], actions=self.actions[idx], rewards=self.rewards[idx],
            next_obs=self.next_obs[idx], dones=self.dones[idx], discounts=self.discounts[idx],
            weights=weights, idx=idx,
        )

    def sample(self, batch_size: int) -> dict:
        idx = self.rng.integers(0, self.size, batch_size)
        return self._batch(idx, np.ones(batch_size, dtype=np.float32))

    def update_priorities(self, idx, td_errors) -> None:  # uniform replay ignores priorities
        pass


class PrioritizedReplayBuffer(ReplayBuffer):
    def __init__(self, capacity: int, obs_dim: int, seed: int = 0, alpha: float = 0.6,
                 beta: float = 0.4, eps: float = 1e-3):
        super().__init__(capacity, obs_dim, seed)
        self.alpha, self.beta, self.eps = alpha, beta, eps
        self.priorities = np.zeros(capacity, dtype=np.float64)
        self.max_priority = 1.0

    def add(self, obs, actions, rewards, next_obs, dones, discounts=1.0) -> np.ndarray:
        idx = super().add(obs, actions, rewards, next_obs, dones, discounts)
        self.priorities[idx] = self.max_priority
        return idx

    def sample(self, batch_size: int) -> dict:
        p = self.priorities[: self.size] ** self.alpha
        p /= p.sum()
        idx = self.rng.choice(self.size, batch_size, p=p)
        w = (self.size * p[idx]) ** (-self.beta)
        return self._batch(idx, (w / w.max()).astype(np.float32))

    def update_priorities(self, idx, td_errors) -> None:
        pr = np.abs(np.asarray(td_errors, dtype=np.float64)) + self.eps
        self.priorities[idx] = pr
        self.max_priority = max(self.max_priority, float(pr.max()))


class TrajectoryRecorder:
    """Keeps each env's running episode; when it ends, yields per-drone n-step transitions.

    obs[b, k] is the observation at step k of env b's episode (k = 0 right after reset, k + 1
    the one after the k-th joint action, before any auto-reset).
    """

    def __init__(self, num_envs: int, n_drones: int, obs_dim: int, max_steps: int, n: int, gamma: float):
        self.n, self.gamma = n, gamma
        self.obs = np.zeros((num_envs, max_steps + 1, n_drones, obs_dim), dtype=np.float32)
        self.act = np.zeros((num_envs, max_steps, n_drones), dtype=np.int64)
        self.rew = np.zeros((num_envs, max_steps, n_drones), dtype=np.float64)
        self.live = np.zeros((num_envs, max_steps, n_drones), dtype=bool)
        self.term = np.zeros((num_envs, max_steps, n_drones), dtype=bool)

    def start(self, rows: np.ndarray, obs: np.ndarray) -> None:
        self.obs[rows, 0] = obs

    def record(self, t: np.ndarray, actions, rewards, live, terminated, next_obs) -> None:
        b = np.arange(t.size)
        self.act[b, t], self.rew[b, t], self.live[b, t], self.term[b, t] = actions, rewards, live, terminated
        self.obs[b, t + 1] = next_obs

    def flush(self, b: int, length: int) -> tuple[np.ndarray, ...]:
        from services.grid.dqn import nstep_returns

        parts = []
        for i in range(self.obs.shape[2]):
            steps = int(self.live[b, :length, i].sum())  # a drone flies from step 0 until it stops
            if steps == 0:
                continue
            g, m = nstep_returns(self.rew[b, :steps, i], self.n, self.gamma)
            t = np.arange(steps)
            done = self.term[b, steps - 1, i] & (t + m == steps)
            parts.append((self.obs[b, t, i], self.act[b, t, i], g, self.obs[b, t + m, i],
                          done.astype(np.float32), self.gamma**m))
        return tuple(np.concatenate(x) for x in zip(*parts))
