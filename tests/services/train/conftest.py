"""Shared fixtures of the train tests: a toy shard set and one small trained run."""

from __future__ import annotations

from pathlib import Path

import pytest

from services.train.config import Settings
from services.train.fit import fit
from scripts.toydata import write_toy_shards

TOY_SAMPLES = 96
TOY_CLASSES = 4


def toy_settings(shards: Path, run_dir: Path, **overrides) -> Settings:
    """Settings for a quick CPU run on the toy set (overridable)."""
    base = dict(shards=[shards], run_dir=run_dir, arch="compact", head="classifier", num_classes=TOY_CLASSES,
                batch_size=8, lr=2e-3, warmup_steps=2, max_steps=16, log_every=2, eval_every=1000,
                checkpoint_every=1000, val_batches=4, val_fraction=0.2, num_workers=0, shuffle_buffer=32,
                device="cpu", seed=0)
    return Settings(**{**base, **overrides})


@pytest.fixture(scope="session")
def toy_shards(tmp_path_factory) -> Path:
    folder = tmp_path_factory.mktemp("toy") / "shards"
    write_toy_shards(folder, TOY_SAMPLES, num_shards=4, seed=0)
    return folder


@pytest.fixture(scope="session")
def trained_run(toy_shards, tmp_path_factory):
    """A compact K=4 classifier trained for 16 steps on the toy set: (FitResult, Settings)."""
    settings = toy_settings(toy_shards, tmp_path_factory.mktemp("runs") / "trained")
    return fit(settings, command="pytest trained_run"), settings
