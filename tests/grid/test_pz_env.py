"""PettingZoo parallel API test, and that the wrapper plays by the core rules."""

import numpy as np
from pettingzoo.test import parallel_api_test

from services.grid import env as E
from services.grid.pz_env import GridParallelEnv


def test_parallel_api():
    parallel_api_test(GridParallelEnv(), num_cycles=200)


def test_agents_leave_when_they_stop_and_reset_is_seeded():
    env = GridParallelEnv()
    env.reset(seed=4)
    first = env.state.obstacles.copy()
    obs, rewards, terms, truncs, _ = env.step({a: E.UP for a in env.agents})
    # drones 0 and 1 start on the top row: moving up leaves the grid
    assert terms["drone_0"] and terms["drone_1"] and rewards["drone_0"] == -50.0
    assert env.agents == ["drone_2", "drone_3"]
    env.reset(seed=4)
    assert (env.state.obstacles == first).all()
    env.reset()
    assert not (env.state.obstacles == first).all()
    o, _ = env.reset(seed=4, options={"n_obstacles": 7})
    assert env.state.obstacles.sum() == 7 and o["drone_0"].shape == (E.OBS_DIM,)
    assert env.observation_space("drone_0").contains(o["drone_0"])


def test_observation_space_covers_a_longer_step_limit():
    env = GridParallelEnv(n_obstacles=0, max_steps=800)
    env.reset(seed=0)
    for k in range(520):  # drone 2 (start (19, 0)) flies up and down: 520 cells travelled
        obs, *_ = env.step({"drone_2": E.UP if k % 2 == 0 else E.DOWN})
    assert "drone_2" in env.agents and obs["drone_2"][4] == 13.0
    assert env.observation_space("drone_2").contains(obs["drone_2"])
