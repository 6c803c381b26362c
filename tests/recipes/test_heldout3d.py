"""The recipe's held-out-subject step on a tiny subject, the photo fixture and the fixture model."""

from __future__ import annotations

import json
import shutil

import numpy as np
import pytest

from recipes.default import heldout3d as step
from recipes.default import recipe
from recipes.default.context import load_recipe
from services.train.heldout import REFERENCE, TRAINING_MEAN
from shared.shards import list_shards
from scripts.fixture_model import build_model_dir
from tests.services.synth.heldout_support import (INCLUDED_IDS, LSP_FIXTURE, SEQUENCES, STANDING,
                                                  write_h36m_subject)


@pytest.fixture
def tiny_cfg(tmp_path):
    """A config of the recipe's shape over tiny data: subject S9 (3 poses), training MoCap S1 (standing)."""
    data = tmp_path / "data"
    write_h36m_subject(data / "h36m" / "S9.npz", SEQUENCES)
    write_h36m_subject(data / "h36m" / "S1.npz", {"directions_1": STANDING})
    ids = tmp_path / "val_ids.json"
    ids.write_text(json.dumps({"ids": INCLUDED_IDS}))
    return {"data": str(data),
            "synthesis": {"mocap": ["h36m:h36m/S1.npz"], "images": [f"lsp:{LSP_FIXTURE}"], "exclude_ids": str(ids)},
            "heldout3d": {"subject": "h36m:h36m/S9.npz", "num_poses": 3, "seed": 1, "shard_size": 2}}


def tiny_recipe(cfg, tmp_path):
    """The recipe over ``cfg``, its root and model folder in ``tmp_path``."""
    return load_recipe(tmp_path / "root", tmp_path / "data", build_model_dir(tmp_path / "model"), cfg)


def test_the_step_builds_the_shard_checks_it_and_measures_the_model(tiny_cfg, tmp_path, capsys):
    root = tmp_path / "root"
    report = step.heldout3d_step(tiny_recipe(tiny_cfg, tmp_path))
    assert len(list_shards(root / "heldout3d")) == 2
    saved = json.loads((root / "eval_heldout3d.json").read_text())
    assert set(saved["results"]) == set(report["results"]) and REFERENCE in saved["results"]
    assert TRAINING_MEAN not in saved["results"]  # the fixture model has no weights.pt, so no mean pose
    upright = np.array(saved["results"][REFERENCE]["per_sample_top1"]["pa_mpjpe"])
    assert upright.min() < 2e-3 and upright.max() > 10  # the standing sample is the upright pose itself
    printed = capsys.readouterr().out
    assert "held out:" in printed and "3D on the held-out subject: 3 images" in printed
    again = step.heldout3d_step(tiny_recipe(tiny_cfg, tmp_path))  # the complete shard is kept
    assert again["results"].keys() == report["results"].keys()


def test_training_mocap_that_holds_the_subject_stops_the_step(tiny_cfg, tmp_path):
    cfg = {**tiny_cfg, "synthesis": {**tiny_cfg["synthesis"], "mocap": ["h36m:h36m"]}}
    with pytest.raises(SystemExit, match="holds the held-out subject S9.npz"):
        step.heldout3d_step(tiny_recipe(cfg, tmp_path))


def test_training_shards_that_show_the_subject_stop_the_step(tiny_cfg, tmp_path):
    tiny = tiny_recipe(tiny_cfg, tmp_path)
    shard = step.build_shard(tiny)
    shutil.copytree(shard, tiny.root / "shards")
    with pytest.raises(SystemExit, match="shows the held-out subject"):
        step.check(tiny, shard)


def test_the_default_config_trains_without_the_held_out_subject():
    default = load_recipe()
    cfg = default.cfg
    (fmt, subject), = default.sources([cfg["heldout3d"]["subject"]])
    for tfmt, path in default.sources(cfg["synthesis"]["mocap"]):
        assert not (tfmt == fmt and (path == subject or path in subject.parents)), path
    assert "heldout3d" in recipe.STEPS
