"""CLI: clear errors on bad input."""

from services.grid.cli import main


def test_bad_input_gives_clear_errors(capsys, tmp_path):
    assert main(["eval", "--checkpoint", str(tmp_path / "nope.pt"), "--no-planner"]) == 2
    assert "checkpoint not found" in capsys.readouterr().err
    assert main(["eval", "--episodes", "0"]) == 2
    assert "positive integer" in capsys.readouterr().err
    assert main(["train", "--arch", "transformer"]) == 2
    assert "invalid choice" in capsys.readouterr().err
    assert main(["train", "--minutes", "-1"]) == 2
    assert "--minutes must be positive" in capsys.readouterr().err
    assert main(["train", "--extra-obs", "maybe"]) == 2
    assert "expected true/false" in capsys.readouterr().err
    assert main(["fly"]) == 2


def test_eval_writes_table_and_json(tmp_path, capsys):
    import json

    import torch

    from services.grid.model import make_qnet

    ckpt = tmp_path / "m" / "model.pt"
    ckpt.parent.mkdir()
    torch.save({"arch": "mlp", "extra_obs": True, "state_dict": make_qnet("mlp").state_dict()}, ckpt)
    out = tmp_path / "eval.json"
    assert main(["eval", "--checkpoint", str(ckpt), "--no-ablations", "--episodes", "4", "--seed", "9",
                 "--json", str(out)]) == 0
    table = capsys.readouterr().out
    assert "planner" in table and "hand rule" in table and "held-out layouts: 4" in table
    data = json.loads(out.read_text())
    assert data["seed"] == 9 and [r["episodes"] for r in data["results"]] == [4, 4, 4]
    assert data["results"][0]["success_all"] == 1.0


def test_train_refuses_settings_that_crash_or_never_learn(capsys, tmp_path):
    base = ["train", "--out-dir", str(tmp_path), "--max-episodes", "1", "--no-progress"]
    # the replay holds at most 1000 transitions, so 5000 are never stored: zero updates, exit 0
    assert main(base + ["--buffer-size", "1000", "--batch-size", "32"]) == 2
    assert "--learning-starts (5000) exceeds --buffer-size (1000)" in capsys.readouterr().err
    # zero divisors used to end in a ZeroDivisionError traceback
    assert main(base + ["--target-sync-episodes", "0"]) == 2
    assert "--target-sync-episodes must be at least 1" in capsys.readouterr().err
    assert main(base + ["--train-every", "0"]) == 2
    assert "--train-every must be at least 1" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())  # refused before any artefact is written
