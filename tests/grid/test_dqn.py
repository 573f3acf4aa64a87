"""TD target, loss, epsilon schedule and replay as pure functions."""

import numpy as np
import pytest
import torch

from services.grid.dqn import dqn_loss, epsilon, epsilon_greedy, td_target
from services.grid.replay import PrioritizedReplayBuffer, ReplayBuffer


def test_td_target_max_and_terminal():
    r = torch.tensor([1.0, 2.0])
    d = torch.tensor([0.0, 1.0])
    nq = torch.tensor([[0.0, 3.0, 1.0], [5.0, 5.0, 5.0]])
    y = td_target(r, d, nq, gamma=0.9)
    assert y.tolist() == pytest.approx([1.0 + 0.9 * 3.0, 2.0])


def test_td_target_double_dqn_uses_online_argmax():
    r = torch.tensor([0.0])
    d = torch.tensor([0.0])
    target_q = torch.tensor([[10.0, 1.0]])
    online_q = torch.tensor([[0.0, 2.0]])  # online prefers action 1
    assert td_target(r, d, target_q, 0.5, online_q).item() == pytest.approx(0.5)
    assert td_target(r, d, target_q, 0.5).item() == pytest.approx(5.0)


def test_huber_loss_quadratic_then_linear_and_weights():
    q = torch.tensor([[0.0, 0.5], [0.0, 0.0]], requires_grad=True)
    a = torch.tensor([1, 0])
    y = torch.tensor([0.0, 3.0])
    loss, td = dqn_loss(q, a, y)
    assert loss.item() == pytest.approx((0.5 * 0.25 + (3.0 - 0.5)) / 2)
    assert td.tolist() == pytest.approx([-0.5, 3.0])
    loss_w, _ = dqn_loss(q, a, y, torch.tensor([0.0, 1.0]))
    assert loss_w.item() == pytest.approx(2.5 / 2)
    loss.backward()
    assert q.grad[1, 1] == 0 and q.grad[0, 0] == 0  # only taken actions get gradient


def test_epsilon_schedule():
    assert epsilon(0) == 1.0
    assert epsilon(1) == pytest.approx(0.997)
    assert epsilon(100) == pytest.approx(0.997**100)
    assert epsilon(10_000) == 0.01


def test_epsilon_greedy_extremes():
    rng = np.random.default_rng(0)
    q = np.tile(np.array([0.0, 0.0, 9.0, 0.0, 0.0]), (1000, 1))
    assert (epsilon_greedy(q, 0.0, rng) == 2).all()
    share = (epsilon_greedy(q, 1.0, rng) == 2).mean()
    assert 0.12 < share < 0.28


def test_replay_ring_buffer_wraps():
    rb = ReplayBuffer(5, 2)
    for k in range(3):
        o = np.full((3, 2), k, dtype=np.float32)
        rb.add(o, np.full(3, k), np.full(3, k), o, np.zeros(3))
    assert rb.size == 5 and rb.pos == 4
    assert sorted(rb.actions.tolist()) == [1, 1, 2, 2, 2]
    b = rb.sample(64)
    assert set(b["actions"].tolist()) <= {1, 2} and (b["weights"] == 1).all()


def test_prioritized_replay_prefers_large_td_errors():
    rb = PrioritizedReplayBuffer(100, 1, seed=0, alpha=1.0, beta=1.0)
    rb.add(np.zeros((100, 1)), np.arange(100), np.zeros(100), np.zeros((100, 1)), np.zeros(100))
    td = np.full(100, 0.01)
    td[7] = 100.0
    rb.update_priorities(np.arange(100), td)
    b = rb.sample(1000)
    assert (b["idx"] == 7).mean() > 0.9
    assert b["weights"][b["idx"] == 7].max() < b["weights"].max() + 1e-6
    assert b["weights"][b["idx"] != 7].min() == pytest.approx(1.0)


def test_nstep_returns():
    from services.grid.dqn import nstep_returns

    g, m = nstep_returns(np.array([1.0, 2.0, 3.0, 4.0]), n=2, gamma=0.5)
    assert g.tolist() == pytest.approx([1 + 0.5 * 2, 2 + 0.5 * 3, 3 + 0.5 * 4, 4])
    assert m.tolist() == [2, 2, 2, 1]
    g1, m1 = nstep_returns(np.array([1.0, 2.0]), n=1, gamma=0.5)
    assert g1.tolist() == [1.0, 2.0] and m1.tolist() == [1, 1]


def test_trajectory_recorder_builds_nstep_transitions():
    from services.grid.replay import TrajectoryRecorder

    rec = TrajectoryRecorder(num_envs=1, n_drones=2, obs_dim=1, max_steps=10, n=3, gamma=0.5)
    rec.start(np.array([0]), np.array([[[0.0], [0.0]]]))
    # drone 0 flies 4 steps then terminates; drone 1 stops after 1 step (terminal too)
    for t in range(4):
        live = np.array([[True, t == 0]])
        term = np.array([[t == 3, t == 0]])
        rec.record(np.array([t]), np.array([[t, 4]]), np.array([[1.0, 7.0]]) * live, live, term,
                   np.array([[[t + 1.0], [t + 1.0]]]))
    obs, act, g, nxt, done, disc = rec.flush(0, 4)
    assert obs[:, 0].tolist() == [0, 1, 2, 3, 0] and act.tolist() == [0, 1, 2, 3, 4]
    assert g.tolist() == pytest.approx([1.75, 1.75, 1.5, 1.0, 7.0])
    assert nxt[:, 0].tolist() == [3, 4, 4, 4, 1]
    assert done.tolist() == [0, 1, 1, 1, 1]
    assert disc.tolist() == pytest.approx([0.125, 0.125, 0.25, 0.5, 0.5])
