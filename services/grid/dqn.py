"""Pure DQN pieces (paper §9.1): TD target, loss, epsilon schedule, epsilon-greedy actions."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F


def td_target(
    rewards: torch.Tensor,
    dones: torch.Tensor,
    next_q_target: torch.Tensor,
    gamma: float | torch.Tensor,
    next_q_online: torch.Tensor | None = None,
) -> torch.Tensor:
    """y = r + gamma (1 - d) Q_target(s', a*).

    ``gamma`` may be a per-sample tensor (gamma^m for m-step returns).

    a* = argmax Q_target(s', .) as in the paper, or argmax Q_online(s', .) when
    ``next_q_online`` is given (double DQN).
    """
    if next_q_online is None:
        best = next_q_target.max(dim=1).values
    else:
        best = next_q_target.gather(1, next_q_online.argmax(dim=1, keepdim=True)).squeeze(1)
    return rewards + gamma * (1.0 - dones) * best


def dqn_loss(
    q: torch.Tensor, actions: torch.Tensor, target: torch.Tensor, weights: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor]:
    """Mean (importance-weighted) Huber / SmoothL1 loss of Q(s, a) against y; also the TD errors."""
    q_sa = q.gather(1, actions[:, None]).squeeze(1)
    per = F.smooth_l1_loss(q_sa, target.detach(), reduction="none")
    if weights is not None:
        per = per * weights
    return per.mean(), (target - q_sa).detach()


def epsilon(episode: int, start: float = 1.0, decay: float = 0.997, floor: float = 0.01) -> float:
    """Epsilon after ``episode`` completed episodes: start * decay^episode, at least floor."""
    return max(floor, start * decay**episode)


def epsilon_greedy(q: np.ndarray, eps: float, rng: np.random.Generator) -> np.ndarray:
    """Per-row argmax of q (…, A), replaced by a uniform action with probability eps."""
    greedy = q.argmax(-1)
    random = rng.integers(0, q.shape[-1], greedy.shape)
    return np.where(rng.random(greedy.shape) < eps, random, greedy)


def nstep_returns(rewards: np.ndarray, n: int, gamma: float) -> tuple[np.ndarray, np.ndarray]:
    """n-step returns of one drone's reward sequence r_0..r_{L-1}.

    Returns (G, m): G_t = sum_{k<m_t} gamma^k r_{t+k} with m_t = min(n, L - t) steps; the
    bootstrap state is s_{t+m_t} with discount gamma^m_t (no bootstrap if that is a terminal).
    """
    rewards = np.asarray(rewards, dtype=np.float64)
    length = rewards.size
    t = np.arange(length)
    m = np.minimum(n, length - t)
    padded = np.concatenate([rewards, np.zeros(n)])
    g = np.zeros(length)
    for k in range(n):
        g += np.where(k < m, gamma**k * padded[t + k], 0.0)
    return g, m
