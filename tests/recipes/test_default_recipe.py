"""The default recipe builds CLI commands that the real parsers accept, in the documented order."""

import json

import pytest

from recipes.default import recipe
from services.train.__main__ import build_parser


@pytest.fixture
def commands(monkeypatch):
    ran = []
    monkeypatch.setattr(recipe, "run", lambda cmd: ran.append(cmd[3:]))  # drop "python -m services.train"
    return ran


def test_finetune_starts_from_fit_on_lifted_photos_and_some_synthetic_shards(tmp_path, commands):
    cfg = json.loads(recipe.CONFIG.read_text())
    (tmp_path / "shards").mkdir()
    for i in range(8):
        (tmp_path / "shards" / f"shard-{i:05d}.tar").write_bytes(b"")
    recipe.fit(cfg, tmp_path)
    recipe.lift(cfg, tmp_path)
    recipe.finetune(cfg, tmp_path)
    fit_args, lift_args, tune_args = (vars(build_parser().parse_args(c)) for c in commands)
    assert fit_args["shards"] == [tmp_path / "shards"] and fit_args["roll_prob"] == cfg["fit"]["roll_prob"]
    assert lift_args["classes"] == tmp_path / "train" and lift_args["exclude_ids"].name == "val_ids.json"
    n = cfg["finetune"]["synthetic_shards"]
    assert tune_args["init_from"] == tmp_path / "train"
    assert tune_args["shards"] == [tmp_path / "lifted"] + [tmp_path / "shards" / f"shard-{i:05d}.tar" for i in range(n)]
    assert tune_args["lr"] == cfg["finetune"]["lr"] and tune_args["num_classes"] == cfg["fit"]["num_classes"]
    # A run with a checkpoint resumes instead.
    (tmp_path / "finetune").mkdir()
    (tmp_path / "finetune" / "checkpoint.pt").write_bytes(b"")
    recipe.finetune(cfg, tmp_path)
    assert commands[-1][:2] == ["fit", "--resume"]


def test_the_shipped_run_is_one_the_recipe_evaluates():
    cfg = json.loads(recipe.CONFIG.read_text())
    assert cfg["ship"] in recipe.RUNS and set(cfg["model_ids"]) == set(recipe.RUNS)


@pytest.mark.parametrize("flip_test", [False, True])
def test_exports_pass_the_flip_and_the_class_means_variant(tmp_path, commands, flip_test):
    cfg = {**json.loads(recipe.CONFIG.read_text()), "flip_test": flip_test}
    for name in ("model", "classes"):  # what the (not run) export command would have written
        (tmp_path / name).mkdir()
        (tmp_path / name / "model.json").write_text('{"training": {}}')
    recipe.export(cfg, tmp_path, tmp_path / "model", "finetune")
    recipe.export(cfg, tmp_path, tmp_path / "classes", "finetune", refine=False)
    shipped, classes = (vars(build_parser().parse_args(c)) for c in commands)
    assert shipped["flip"] is classes["flip"] is flip_test
    assert shipped["refine"] and not classes["refine"]
    assert classes["model_id"] == shipped["model_id"] + "-class-means"
