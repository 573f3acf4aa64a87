"""Attention DQN trainer for the grid world (paper §3.1.3, §9.1), CleanRL style.

Reads top to bottom: hyperparameters, seeding, env, networks, loop, artefacts. Every
artefact lives in ``<out_dir>/<run_name>/``: model.pt (best on validation layouts),
episodes.csv (one row per episode, the paper's columns), curves.png, run.json.
"""

from __future__ import annotations

import csv
import json
import logging
import random
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from services.grid import env as E
from services.grid.dqn import dqn_loss, epsilon, epsilon_greedy, td_target
from services.grid.evaluate import greedy_policy, heldout_layouts, rollout
from services.grid.model import ARCHS, make_qnet
from services.grid.replay import PrioritizedReplayBuffer, ReplayBuffer, TrajectoryRecorder
from services.grid.vec_env import VecGridEnv

log = logging.getLogger(__name__)
CSV_COLUMNS = ["episode", "total_reward", "steps", "collisions", "success_rate", "timeout",
               "avg_distance", "epsilon", "n_obstacles", "all_arrived"]


def _h(default, help_):
    return field(default=default, metadata={"help": help_})


@dataclass
class Args:
    run_name: str = _h("", "names every artefact; default '<arch>_<obs>_s<seed>'")
    out_dir: str = _h("results/grid", "artefacts go to <out_dir>/<run_name>/")
    seed: int = _h(1, "seeds torch, numpy, python and the training layout stream")
    arch: str = _h("attention", f"Q-network: one of {ARCHS}")
    extra_obs: bool = _h(True, "add the BFS distance channel and neighbour tokens (deviation)")
    torch_threads: int = _h(1, "torch intra-op threads (the machine is shared)")
    minutes: float = _h(25.0, "wall-clock training budget in minutes")
    max_episodes: int = _h(1_000_000, "stop after this many episodes")
    num_envs: int = _h(16, "episodes stepped in parallel (deviation: the paper runs one)")
    max_steps: int = _h(E.MAX_STEPS, "step limit per episode")
    gamma: float = _h(0.99, "discount factor")
    learning_rate: float = _h(2.5e-4, "Adam learning rate")
    buffer_size: int = _h(100_000, "replay capacity in drone transitions")
    batch_size: int = _h(512, "minibatch size")
    learning_starts: int = _h(5_000, "transitions stored before learning begins")
    train_every: int = _h(1, "gradient steps happen every this many vector steps")
    target_sync_episodes: int = _h(25, "copy the online net into the target net every N episodes")
    eps_start: float = _h(1.0, "initial epsilon")
    eps_decay: float = _h(0.997, "epsilon multiplier per episode")
    eps_min: float = _h(0.01, "epsilon floor")
    grad_clip: float = _h(5.0, "gradient norm clip")
    n_step: int = _h(1, "n-step returns (deviation when > 1; 1 = the paper's one-step target)")
    double_dqn: bool = _h(True, "double DQN target (deviation; False = the paper's max target)")
    reward_scale: float = _h(0.01, "rewards are multiplied by this inside the loss (deviation)")
    prioritized: bool = _h(False, "prioritised replay (the paper's remedy for forgetting)")
    per_alpha: float = _h(0.6, "prioritised replay exponent")
    per_beta: float = _h(0.4, "prioritised replay importance-weight exponent")
    curriculum_start: int = _h(5, "obstacles at the first episode")
    curriculum_every: int = _h(100, "one more obstacle every this many episodes")
    curriculum_max: int = _h(20, "obstacle cap")
    valid_every_minutes: float = _h(2.0, "greedy check on validation layouts this often")
    valid_episodes: int = _h(200, "validation layouts (VALID_STREAM, 20 obstacles)")
    log_every_seconds: float = _h(30.0, "log a summary line this often")

    def validate(self) -> None:
        """Refuse settings the loop cannot run: a zero divisor, or a replay that never fills."""
        if self.arch not in ARCHS:
            raise ValueError(f"unknown arch {self.arch!r}; choose from {ARCHS}")
        for name in ("num_envs", "max_steps", "buffer_size", "batch_size", "train_every",
                     "target_sync_episodes", "n_step", "valid_episodes", "torch_threads"):
            if getattr(self, name) < 1:
                raise ValueError(f"--{name.replace('_', '-')} must be at least 1, got {getattr(self, name)}")
        if self.learning_starts > self.buffer_size:
            raise ValueError(f"--learning-starts ({self.learning_starts}) exceeds --buffer-size "
                             f"({self.buffer_size}): the replay never fills enough to learn")

    def resolved_run_name(self) -> str:
        return self.run_name or f"{self.arch}_{'extra' if self.extra_obs else 'paper'}obs_s{self.seed}"


def git_commit() -> str:
    """HEAD, with '+dirty' if services/grid has uncommitted changes (call it at the start)."""
    try:
        head = subprocess.run(["git", "rev-parse", "HEAD"], capture_output=True, text=True,
                              check=True).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain", "--", "services/grid"],
                               capture_output=True, text=True, check=True).stdout.strip()
        return head + ("+dirty" if dirty else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def save_checkpoint(path: Path, qnet: torch.nn.Module, args: Args, extra: dict) -> None:
    torch.save({"arch": args.arch, "extra_obs": args.extra_obs, "state_dict": qnet.state_dict(),
                "args": asdict(args), **extra}, path)


def plot_curves(csv_path: Path, png_path: Path, title: str) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = list(csv.DictReader(csv_path.open()))
    if not rows:
        return
    ep = np.array([int(r["episode"]) for r in rows])
    cols = {k: np.array([float(r[k]) for r in rows]) for k in
            ("total_reward", "steps", "collisions", "success_rate", "all_arrived", "epsilon")}
    w = max(1, len(rows) // 200)

    def smooth(x):
        return np.convolve(x, np.ones(w) / w, mode="valid")

    fig, ax = plt.subplots(2, 2, figsize=(11, 7))
    for a, (key, label) in zip(ax.flat, [("total_reward", "total reward"), ("all_arrived", "all four at goal"),
                                         ("collisions", "collisions / episode"), ("steps", "steps")]):
        a.plot(ep[w - 1:], smooth(cols[key]))
        a.set_title(f"{label} (mean of {w})")
        a.set_xlabel("episode")
    ax[0, 1].plot(ep, cols["epsilon"], "--", label="epsilon")
    ax[0, 1].legend()
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(png_path, dpi=90)
    plt.close(fig)


def train(args: Args, progress: bool = True) -> dict:
    args.validate()
    run_name = args.resolved_run_name()
    run_dir = Path(args.out_dir) / run_name
    run_dir.mkdir(parents=True, exist_ok=True)
    commit = git_commit()  # the code this run starts from (others commit to the branch meanwhile)
    log.info("run %s -> %s\n%s", run_name, run_dir, json.dumps(asdict(args), indent=1))

    # seeding, in one block
    random.seed(args.seed)
    np.random.seed(args.seed)
    torch.manual_seed(args.seed)
    torch.set_num_threads(args.torch_threads)
    act_rng = np.random.default_rng(args.seed)

    env = VecGridEnv(
        args.num_envs, seed=args.seed, stream=E.TRAIN_STREAM, max_steps=args.max_steps,
        curriculum=E.Curriculum(args.curriculum_start, args.curriculum_every, args.curriculum_max),
        extra_obs=args.extra_obs,
    )
    valid_obstacles, valid_dist = heldout_layouts(args.valid_episodes, args.seed, stream=E.VALID_STREAM)

    qnet = make_qnet(args.arch)
    target = make_qnet(args.arch)
    target.load_state_dict(qnet.state_dict())
    optimizer = torch.optim.Adam(qnet.parameters(), lr=args.learning_rate)
    buffer_cls = PrioritizedReplayBuffer if args.prioritized else ReplayBuffer
    kw = dict(alpha=args.per_alpha, beta=args.per_beta) if args.prioritized else {}
    rb = buffer_cls(args.buffer_size, E.OBS_DIM, seed=args.seed, **kw)

    csv_path = run_dir / "episodes.csv"
    csv_file = csv_path.open("w", newline="")
    writer = csv.writer(csv_file)
    writer.writerow(CSV_COLUMNS)

    obs = env.reset()
    recorder = None
    if args.n_step > 1:  # n-step transitions are assembled per drone when its episode ends
        recorder = TrajectoryRecorder(args.num_envs, E.N_DRONES, E.OBS_DIM, args.max_steps,
                                      args.n_step, args.gamma)
        recorder.start(np.arange(args.num_envs), obs)
    start = time.time()
    budget = 60.0 * args.minutes
    episodes = grad_steps = vec_steps = transitions = 0
    eps = args.eps_start
    best = {"success_all": -1.0}
    recent: list = []
    last_log = last_valid = start
    loss_val = float("nan")
    bar = tqdm(total=int(budget), unit="s", disable=not progress, desc=run_name)

    while time.time() - start < budget and episodes < args.max_episodes:
        # act: one shared network, each drone epsilon-greedy on its own observation
        live = env.state.active.copy()
        t_before = env.state.t.copy()
        with torch.no_grad():
            q = qnet(torch.from_numpy(obs.reshape(-1, E.OBS_DIM))).numpy()
        actions = epsilon_greedy(q, eps, act_rng).reshape(args.num_envs, E.N_DRONES)
        next_obs, out, finished = env.step(actions)
        vec_steps += 1

        # store one transition per drone that acted; truncation bootstraps, termination not
        transitions += int(live.sum())
        if recorder is None:
            rb.add(obs[live], actions[live], out.rewards[live] * args.reward_scale, next_obs[live],
                   out.terminated[live].astype(np.float32), args.gamma)
        else:
            recorder.record(t_before, actions, out.rewards * args.reward_scale, live, out.terminated,
                            next_obs)
            done_rows = np.nonzero(out.done)[0]
            for b_ in done_rows:
                rb.add(*recorder.flush(b_, int(t_before[b_]) + 1))
            recorder.start(done_rows, env.obs[done_rows])
        obs = env.obs

        for ep in finished:
            episodes += 1
            writer.writerow([episodes, f"{ep.total_reward:.2f}", ep.steps, ep.collisions,
                             f"{ep.success_rate:.2f}", int(ep.timeout), f"{ep.avg_distance:.3f}",
                             f"{eps:.4f}", ep.n_obstacles, int(ep.all_arrived)])
            recent.append(ep)
            eps = epsilon(episodes, args.eps_start, args.eps_decay, args.eps_min)
            if episodes % args.target_sync_episodes == 0:
                target.load_state_dict(qnet.state_dict())

        # learn
        if rb.size >= args.learning_starts and vec_steps % args.train_every == 0:
            b = rb.sample(args.batch_size)
            o, o2 = torch.from_numpy(b["obs"]), torch.from_numpy(b["next_obs"])
            with torch.no_grad():
                next_online = qnet(o2) if args.double_dqn else None
                y = td_target(torch.from_numpy(b["rewards"]), torch.from_numpy(b["dones"]),
                              target(o2), torch.from_numpy(b["discounts"]), next_online)
            loss, td = dqn_loss(qnet(o), torch.from_numpy(b["actions"]), y,
                                torch.from_numpy(b["weights"]))
            optimizer.zero_grad()
            loss.backward()
            torch.nn.utils.clip_grad_norm_(qnet.parameters(), args.grad_clip)
            optimizer.step()
            rb.update_priorities(b["idx"], td.numpy())
            grad_steps += 1
            loss_val = float(loss.detach())

        now = time.time()
        bar.n = int(min(now - start, budget))
        bar.refresh()
        if now - last_log >= args.log_every_seconds and recent:
            log.info("t=%4.0fs ep=%d eps=%.3f obst=%d charts/all_arrived=%.3f charts/collisions=%.3f "
                     "charts/steps=%.1f losses/td=%.4f grad_steps=%d sps=%.0f",
                     now - start, episodes, eps, recent[-1].n_obstacles,
                     np.mean([e.all_arrived for e in recent]), np.mean([e.collisions for e in recent]),
                     np.mean([e.steps for e in recent]), loss_val, grad_steps, transitions / (now - start))
            recent = []
            last_log = now
        final = now - start >= budget or episodes >= args.max_episodes
        if (now - last_valid >= 60 * args.valid_every_minutes or final) and grad_steps > 0:
            qnet.eval()
            res, _ = rollout(greedy_policy(qnet), valid_obstacles, valid_dist, "valid", args.extra_obs,
                             args.max_steps)
            qnet.train()
            log.info("t=%4.0fs eval/valid_all_arrived=%.3f eval/valid_collisions=%.3f",
                     now - start, res.success_all, res.collisions_per_episode)
            score = res.success_all - 0.1 * res.collisions_per_episode
            if score > best.get("score", -1e9):
                best = {"score": score, "success_all": res.success_all,
                        "collisions": res.collisions_per_episode, "episode": episodes,
                        "minutes": (now - start) / 60}
                save_checkpoint(run_dir / "model.pt", qnet, args, {"valid": best})
            last_valid = time.time()
            budget += last_valid - now  # validation time does not eat the training budget
    bar.close()
    csv_file.close()
    if "score" not in best:  # never validated (no gradient step yet): keep the final weights
        save_checkpoint(run_dir / "model.pt", qnet, args, {"valid": best})
    wall = time.time() - start
    plot_curves(csv_path, run_dir / "curves.png", run_name)
    summary = {
        "run_name": run_name,
        "command": " ".join(["skylane", "grid", "train"] + sys.argv[3:]) if sys.argv[1:2] == ["grid"]
        else " ".join(sys.argv),
        "git_commit": commit,
        "seed": args.seed,
        "wall_time_s": round(wall, 1),
        "training_budget_s": 60.0 * args.minutes,
        "episodes": episodes,
        "vector_steps": vec_steps,
        "drone_transitions": transitions,
        "gradient_steps": grad_steps,
        "final_epsilon": eps,
        "best_validation": best,
        "torch_threads": args.torch_threads,
        "args": asdict(args),
    }
    (run_dir / "run.json").write_text(json.dumps(summary, indent=2))
    log.info("done: %s", json.dumps({k: summary[k] for k in ("wall_time_s", "episodes", "gradient_steps",
                                                               "best_validation")}))
    return summary


def args_help() -> dict[str, str]:
    return {f.name: f.metadata.get("help", "") for f in fields(Args)}
