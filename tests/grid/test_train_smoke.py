"""A handful of training episodes end to end: artefacts exist and are well formed."""

import csv
import json

import torch

from services.grid import env as E
from services.grid.evaluate import load_checkpoint
from services.grid.train import CSV_COLUMNS, Args, train


def test_trainer_smoke(tmp_path):
    args = Args(out_dir=str(tmp_path), run_name="smoke", minutes=2.0, max_episodes=6, num_envs=2,
                max_steps=40, buffer_size=2000, batch_size=32, learning_starts=64, valid_episodes=4,
                log_every_seconds=0.5)
    summary = train(args, progress=False)
    run = tmp_path / "smoke"
    rows = list(csv.DictReader((run / "episodes.csv").open()))
    assert len(rows) >= 6 and list(rows[0].keys()) == CSV_COLUMNS
    assert [int(r["episode"]) for r in rows] == list(range(1, len(rows) + 1))
    assert all(0 < int(r["steps"]) <= 40 for r in rows)
    assert float(rows[-1]["epsilon"]) < 1.0
    assert summary["gradient_steps"] > 0 and summary["episodes"] == len(rows)
    assert (run / "curves.png").stat().st_size > 1000
    meta = json.loads((run / "run.json").read_text())
    assert meta["seed"] == 1 and meta["wall_time_s"] > 0 and meta["git_commit"]
    qnet, ckpt = load_checkpoint(run / "model.pt")
    assert ckpt["arch"] == "attention" and qnet(torch.zeros(3, E.OBS_DIM)).shape == (3, 5)


def test_trainer_smoke_prioritized_nstep_mlp(tmp_path):
    args = Args(out_dir=str(tmp_path), run_name="per", arch="mlp", prioritized=True, n_step=3,
                minutes=2.0, max_episodes=6, num_envs=2, max_steps=40, buffer_size=2000,
                batch_size=32, learning_starts=64, valid_episodes=4)
    summary = train(args, progress=False)
    assert summary["gradient_steps"] > 0 and summary["episodes"] >= 6
    _, ckpt = load_checkpoint(tmp_path / "per" / "model.pt")
    assert ckpt["arch"] == "mlp" and ckpt["args"]["n_step"] == 3
