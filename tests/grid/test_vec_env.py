"""The batched env: auto-reset, transition observations, curriculum, layout streams."""

import numpy as np

from services.grid import env as E
from services.grid.vec_env import VecGridEnv


def test_autoreset_returns_pre_reset_obs_and_draws_next_layouts():
    env = VecGridEnv(3, seed=2, curriculum=E.Curriculum(5, 2, 20))
    env.reset()
    assert env.layout_index.tolist() == [0, 1, 2]
    acts = np.full((3, 4), E.STAY)
    acts[1] = E.UP  # env 1: drones 0 and 1 fly off the top edge
    acts[1, 2:] = E.DOWN  # drones 2 and 3 fly off the bottom edge
    next_obs, out, finished = env.step(acts)
    assert out.done.tolist() == [False, True, False]
    assert len(finished) == 1 and finished[0].collisions == 4 and finished[0].layout_index == 1
    assert env.layout_index.tolist() == [0, 3, 2]  # the next layout of the training stream
    # next_obs shows the crash (no drone in anyone's neighbourhood, travel unchanged);
    # env.obs is the observation of the fresh episode to act on next
    assert np.allclose(env.obs, E.observe(env.state)) and np.allclose(next_obs[0], env.obs[0])
    fresh, _ = E.make_layouts(5, 2, E.TRAIN_STREAM, [3])
    assert (env.state.obstacles[1] == fresh[0]).all() and env.state.active[1].all()


def test_curriculum_applies_to_new_episodes():
    env = VecGridEnv(4, seed=0, curriculum=E.Curriculum(5, 4, 20))
    env.reset()
    env.step(np.array([[E.UP, E.UP, E.DOWN, E.DOWN]] * 4))  # every episode ends: 4 done, next layouts get 6 obstacles
    assert env.episodes_done == 4
    assert env.state.obstacles.reshape(4, -1).sum(1).tolist() == [6, 6, 6, 6]


def test_fixed_layouts_play_once():
    obstacles, dist = E.make_layouts(20, 0, E.EVAL_STREAM, range(2))
    env = VecGridEnv(2, autoreset=False)
    env.load_layouts(obstacles, dist)
    episodes = []
    acts = np.full((2, 4), E.STAY)
    acts[0] = [E.UP, E.UP, E.DOWN, E.DOWN]  # all four leave the grid at once
    while not env.all_finished:
        episodes += env.step(acts)[2]
    assert sorted(e.layout_index for e in episodes) == [0, 1]
    by = {e.layout_index: e for e in episodes}
    assert by[0].steps == 1 and by[1].steps == E.MAX_STEPS and by[1].timeout
