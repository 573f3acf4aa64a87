"""The committed checkpoint still loads and flies with the current env code (regression guard)."""

from pathlib import Path

import pytest

from services.grid.cli import DEFAULT_CHECKPOINT
from services.grid.evaluate import evaluate_checkpoint, heldout_layouts

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.skipif(not (ROOT / DEFAULT_CHECKPOINT).is_file(), reason="no committed checkpoint")
def test_committed_checkpoint_on_fresh_eval_layouts():
    obstacles, dist = heldout_layouts(50, seed=12345)  # eval stream, a seed not in the table
    res = evaluate_checkpoint(ROOT / DEFAULT_CHECKPOINT, obstacles, dist)
    assert res.episodes == 50
    assert res.success_all >= 0.9 and res.collisions_per_episode <= 0.2
