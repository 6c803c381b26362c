"""The default recipe, run for real on the in-repo sample at a toy size, its working root outside the
repository: every step of ``all``, then ``extend``; a fit stopped by SIGTERM and resumed from that root
ends with the weights of the uninterrupted run."""

import json
import os
import re
import shutil
import signal
import subprocess
from pathlib import Path

import pytest
import torch

from recipes.default import recipe
from recipes.default.context import CONFIG, REPO, load_recipe, repo_commit
from recipes.default.extend import EXTEND_COMMAND, evaluates_last_checkpoint, extend_base, keep_from_old_card
from recipes.default.pipeline import REPRODUCE, RUNS, short_budget
from recipes.default.stages import STOPPED_EXIT, fit_run, set_reproduce
from services.train import fit as fit_module
from services.train.config import Settings
from services.train.fit import load_checkpoint
from services.common.onnx_model import load_model_card
from services.train.lifted_graph import HELDOUT_3D_KEY, LIFTER_NAME, export_lifted
from services.train.lifting import LiftNet
from services.train.lifting_train import save_lifter
from shared.modelcard import CARD_NAME, WEIGHTS_NAME
from tests.services.synth.heldout_support import SEQUENCES, write_h36m_subject

SAMPLE = REPO / "data" / "sample"
#: The held-out photos of the toy recipe: ten of the sample's LSPET photos.
HELD_OUT = [f"lspet-sample/im{k:05d}" for k in range(1, 11)]


def toy_config(folder: Path) -> Path:
    """config.json at a toy size over data/sample (4 MoCap poses x 6 views, a few steps per run)."""
    ids = folder / "held_out.json"
    ids.write_text(json.dumps({"ids": HELD_OUT}))
    cfg = json.loads(CONFIG.read_text())
    cfg["eval_lsp"] = "lspet-sample"
    cfg["synthesis"] = {"mocap": ["bvh:cmu/walk"], "images": ["lsp:lspet-sample"], "exclude_ids": str(ids),
                        "num_poses": 4, "views_per_pose": 6, "seed": 0, "shard_size": 8, "workers": 1}
    cfg["fit"] = {"arch": "compact", "head": "hybrid", "num_classes": 4, "batch_size": 4, "lr": 2e-3,
                  "max_steps": 6, "decay_steps": 6, "warmup_steps": 2, "checkpoint_every": 1000, "eval_every": 1000,
                  "log_every": 1, "val_batches": 2, "val_fraction": 0.25, "num_workers": 0, "shuffle_buffer": 16,
                  "device": "cpu", "precision": "fp32", "seed": 0}
    cfg["finetune"] = {"synthetic_shards": 1, "max_steps": 2, "decay_steps": 2, "warmup_steps": 1}
    cfg["regressor"] = {"head": "regressor", "max_steps": 2, "decay_steps": 2, "warmup_steps": 1}
    cfg["lift"] = {"shard_size": 500}
    cfg["quantize"] = {**cfg["quantize"], "count": 16}
    subject = write_h36m_subject(folder / "h36m" / "S9.npz", SEQUENCES)  # the held-out subject, outside DATA
    cfg["heldout3d"] = {"subject": f"h36m:{subject}", "num_poses": 3, "seed": 1, "shard_size": 2}
    cfg["extend"] = {"synthesis": {"num_poses": 2, "seed": 1}, "fix_sides_px": 20.0, "min_gain_px": -1000.0,
                     "average_with_start": True, "lr": 5e-4, "max_steps": 2, "decay_steps": 2, "warmup_steps": 1,
                     "seed": 1}
    path = folder / "config.json"
    path.write_text(json.dumps(cfg))
    return path


def run_recipe(step: str, root: Path, config: Path, model_dir: Path, *more: str) -> int:
    return recipe.main([step, "--root", str(root), "--data", str(SAMPLE), "--config", str(config),
                        "--model-dir", str(model_dir), *more])


@pytest.fixture(scope="module")
def made(tmp_path_factory):
    """``all`` over a root outside the repository: (root, config, model folder)."""
    folder = tmp_path_factory.mktemp("recipe")
    config, root, model_dir = toy_config(folder), folder / "root", folder / "models" / "default"
    with pytest.MonkeyPatch.context() as env:  # the recipe names its root for the cards it writes
        env.setenv("RECIPE_ROOT", str(root))
        assert run_recipe("all", root, config, model_dir) == 0
    return root, config, model_dir


@pytest.fixture
def shipped_copy(made, tmp_path, monkeypatch):
    """(root, config, a copy of the model ``all`` shipped) for a step that ships again, the root named."""
    root, config, shipped = made
    model_dir = tmp_path / "default"
    shutil.copytree(shipped, model_dir)
    monkeypatch.setenv("RECIPE_ROOT", str(root))
    return root, config, model_dir


@pytest.mark.slow
def test_all_makes_and_ships_the_model_from_an_outside_root(made):
    root, _, model_dir = made
    card = load_model_card(model_dir)
    assert card["id"] == json.loads(CONFIG.read_text())["model_ids"]["finetune"]
    assert (model_dir / "weights.pt").is_file() and card["training"]["reproduce"] == REPRODUCE
    assert card["test_time_flip"] and card["test_time_zoom"] > 1.0
    # Served int8 (config quantize), calibrated on the toy's count of crops.
    assert card["derived"]["step"] == "quantize" and card["derived"]["settings"]["calibration_crops"] == 16
    # The card names the working root as $RECIPE_ROOT and holds no absolute path; its command runs as written.
    text = json.dumps(card)
    assert str(root) not in text and "$RECIPE_ROOT/finetune" in card["training"]["settings"]["run_dir"]
    assert card["training"]["command"].startswith("python -m services.train fit --run-dir $RECIPE_ROOT/finetune ")
    assert card["training"]["init_from"]["path"] == "$RECIPE_ROOT/train"
    for run_name in RUNS:  # each run measured on the held-out photos, with the mean pose and its class means
        results = json.loads((root / f"eval_{run_name}.json").read_text())["results"]
        assert {k.split("/")[-1] for k in results} >= {"mean-pose"}
        assert all(r["samples"] > 0 for r in results.values())
        assert (root / f"eval_{run_name}_classes.json").is_file()
        assert (root / f"eval_{run_name}_synthetic.json").is_file()
    lifted = json.loads((root / "lifted" / "manifest.json").read_text())
    assert lifted["counts"]["images"] > 0 and (root / "eval_regressor.json").is_file()


@pytest.mark.slow
def test_extend_trains_the_shipped_model_further_and_records_the_step(shipped_copy):
    root, config, model_dir = shipped_copy
    card = load_model_card(model_dir)
    assert run_recipe("extend", root, config, model_dir, "--reseed", "2") == 0
    base = extend_base(root, card["version"], reseed=2)
    assert base.name == f"extend-{card['version']}-reseed2"
    run = load_checkpoint(base / "finetune")
    cfg = json.loads(config.read_text())
    # Its seed: the config's, plus one per earlier extend step (none) and 1,000 per reseed.
    assert run["settings"]["seed"] == cfg["extend"]["seed"] + 2000 and run["step"] == cfg["extend"]["max_steps"]
    assert run["settings"]["shards"] == [str(base / "lifted"), str(base / "shards")]
    assert json.loads((base / "shards" / "spec.json").read_text())["seed"] == cfg["extend"]["synthesis"]["seed"] + 2000
    assert json.loads((base / "lifted" / "manifest.json").read_text())["spec"]["lift"]["fix_sides"]["margin_px"] == 20.0
    assert evaluates_last_checkpoint(base, averaged=True)  # the average of the run and its start was measured
    new = load_model_card(model_dir)  # min_gain_px -1000: it ships whatever it scores
    assert new["version"] != card["version"] and new["training"]["averaged_with"]
    step = f"{EXTEND_COMMAND} --reseed 2  # from version {card['version']}, at commit {repo_commit()}"
    assert new["training"]["reproduce"] == [*card["training"]["reproduce"], step]
    assert str(root) not in json.dumps(new)


@pytest.mark.slow
def test_reexport_keeps_the_shipped_lifting_network(shipped_copy):
    root, config, model_dir = shipped_copy
    cfg, card = json.loads(config.read_text()), load_model_card(model_dir)
    torch.manual_seed(0)
    save_lifter(LiftNet(32, 1), model_dir / LIFTER_NAME, {"note": "test"})
    lifted = export_lifted(model_dir / WEIGHTS_NAME, model_dir / LIFTER_NAME, model_dir, 4.0,
                           bool(cfg.get("flip_test")), cfg.get("test_zoom", 1.0), card["id"], weights=True,
                           metrics=card["metrics"], segment_lengths=[266.0, 443.0, 454.0, 426.0, 279.0, 252.0, 177.0],
                           mean_top1=True)
    set_reproduce(model_dir, card["training"]["reproduce"])
    assert run_recipe("reexport", root, config, model_dir) == 0
    new = load_model_card(model_dir)
    # Still lifted, with the same lifter, mean top-1 and segment lengths.
    assert new["lifting"] == lifted["lifting"] and new["answer"] == lifted["answer"]
    assert new["lifting"]["mean_top1"] and new["lifting"]["segment_lengths_mm"]["hip_width"] == 266.0
    # Served int8 again, from the float re-export of the same weights and lifter.
    assert new["derived"]["step"] == "quantize" and new["derived"]["from_version"] != card["version"]


@pytest.mark.slow
def test_a_fit_stopped_by_sigterm_resumes_from_the_outside_root_to_the_uninterrupted_weights(made, tmp_path,
                                                                                              monkeypatch):
    shards, config, model_dir = made[0] / "shards", made[1], made[2]
    cut, whole = tmp_path / "cut", tmp_path / "whole"
    monkeypatch.setenv("RECIPE_ROOT", str(cut))  # given back after the test (the recipe sets it)
    for root in (cut, whole):
        shutil.copytree(shards, root / "shards")
    mtimes = {p.name: p.stat().st_mtime_ns for p in (cut / "shards").glob("shard-*.tar")}
    assert run_recipe("synth", cut, config, model_dir) == 0  # the same spec: complete shards are kept
    assert {p.name: p.stat().st_mtime_ns for p in (cut / "shards").glob("shard-*.tar")} == mtimes
    assert run_recipe("fit", whole, config, model_dir) == 0

    calls, batch_loss = [], fit_module.batch_loss

    def terminated_at_step_3(*args, **kwargs):  # as `kill -TERM` would, during step 3
        calls.append(1)
        if len(calls) == 3:
            signal.raise_signal(signal.SIGTERM)
        return batch_loss(*args, **kwargs)

    monkeypatch.setattr(fit_module, "batch_loss", terminated_at_step_3)
    with pytest.raises(SystemExit) as stopped:
        run_recipe("fit", cut, config, model_dir)
    assert stopped.value.code == STOPPED_EXIT and load_checkpoint(cut / "train")["step"] == 3
    monkeypatch.setattr(fit_module, "batch_loss", batch_loss)
    assert run_recipe("fit", cut, config, model_dir) == 0  # the same command again: it resumes
    resumed, uninterrupted = load_checkpoint(cut / "train"), load_checkpoint(whole / "train")
    assert resumed["step"] == uninterrupted["step"] == 6
    assert resumed["commands"][1] == f"python -m services.train fit --resume --run-dir {cut / 'train'}"
    for name, value in uninterrupted["model"].items():
        torch.testing.assert_close(resumed["model"][name], value, rtol=1e-5, atol=1e-6, msg=name)


def test_a_run_started_with_other_settings_is_not_resumed_under_the_new_config(tmp_path, toy_shards):
    options = {"shards": [toy_shards], "arch": "compact", "head": "classifier", "num_classes": 4, "batch_size": 8,
               "max_steps": 2, "decay_steps": 2, "warmup_steps": 1, "num_workers": 0, "device": "cpu",
               "val_fraction": 0.2, "lr": 2e-3, "seed": 0}
    run_dir = tmp_path / "train"
    fit_run(run_dir, options)
    before = (run_dir / "checkpoint.pt").read_bytes()
    with pytest.raises(SystemExit, match=re.escape("lr: 0.002 in the run, 0.001 now; seed: 0 in the run, 1 now")):
        fit_run(run_dir, {**options, "lr": 1e-3, "seed": 1})
    assert (run_dir / "checkpoint.pt").read_bytes() == before  # nothing ran, nothing lost
    assert load_checkpoint(run_dir)["settings"]["lr"] == Settings(**options).lr


def test_the_config_ships_a_run_it_evaluates_and_names_each_sweep_candidate_once():
    cfg = json.loads(CONFIG.read_text())
    assert cfg["ship"] in RUNS and set(cfg["model_ids"]) == set(RUNS)
    names = [c["name"] for c in cfg["sweep"]["candidates"]]
    assert len(set(names)) == len(names)
    assert {"arch": cfg["fit"]["arch"], "num_classes": cfg["fit"]["num_classes"]} in [
        {k: c[k] for k in ("arch", "num_classes")} for c in cfg["sweep"]["candidates"]]
    assert "sweep" in recipe.EXTRA_STEPS and "sweep" not in recipe.STEPS


def test_a_sweep_run_spends_its_budget_on_one_whole_schedule():
    assert short_budget(40) == {"max_steps": 40, "decay_steps": 40, "warmup_steps": 4, "eval_every": 40,
                                "checkpoint_every": 20}
    assert short_budget(5)["warmup_steps"] == 1 and short_budget(1)["checkpoint_every"] == 1


def test_the_default_root_data_and_model_folder(monkeypatch):
    monkeypatch.delenv("RECIPE_ROOT", raising=False)
    monkeypatch.delenv("MOCAP_DATA", raising=False)
    r = load_recipe()
    assert r.root == (REPO / "var" / "recipes" / "default").resolve() and r.model_dir == REPO / "models" / "default"
    assert r.data == (REPO / json.loads(CONFIG.read_text())["data"]).resolve()
    monkeypatch.setenv("RECIPE_ROOT", "/srv/recipe")
    assert load_recipe().root == Path("/srv/recipe")


@pytest.mark.parametrize("argv", [["fit", "--reseed", "2"], ["extend", "--reseed", "-1"], ["all", "--reseed", "3"]])
def test_reseed_is_refused_outside_extend(argv, capsys):
    with pytest.raises(SystemExit) as exit_:
        recipe.main(argv)
    assert exit_.value.code == 2 and "--reseed" in capsys.readouterr().err


def test_repo_commit_marks_changed_code_but_not_a_replaced_model(tmp_path):
    def git(*args):
        return subprocess.run(["git", *args], cwd=tmp_path, capture_output=True, text=True, check=True).stdout

    git("init", "-q")
    (tmp_path / "models" / "default").mkdir(parents=True)
    (tmp_path / "models" / "default" / "model.json").write_text("{}")
    (tmp_path / "code.py").write_text("x = 1\n")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "start")
    sha = git("rev-parse", "--short=12", "HEAD").strip()
    assert repo_commit(tmp_path) == sha
    (tmp_path / "models" / "default" / "model.json").write_text('{"version": "new"}')  # a new model shipped
    assert repo_commit(tmp_path) == sha
    (tmp_path / "code.py").write_text("x = 2\n")
    assert repo_commit(tmp_path) == sha + "+changes"


def test_an_evaluation_older_than_the_runs_checkpoint_is_stale(tmp_path):
    evaluation, checkpoint = tmp_path / "eval.json", tmp_path / "finetune" / "checkpoint.pt"
    assert not evaluates_last_checkpoint(tmp_path)  # none yet
    evaluation.write_text("{}")
    assert not evaluates_last_checkpoint(tmp_path)  # of no model
    (tmp_path / "model").mkdir()
    (tmp_path / "model" / "model.json").write_text('{"training": {}}')
    assert evaluates_last_checkpoint(tmp_path)  # no run to be newer than it
    assert not evaluates_last_checkpoint(tmp_path, averaged=True)  # of the run alone, not the average
    (tmp_path / "model" / "model.json").write_text('{"training": {"averaged_with": [{"step": 3}]}}')
    assert evaluates_last_checkpoint(tmp_path, averaged=True)
    assert not evaluates_last_checkpoint(tmp_path)  # of the average, where the run alone is asked for
    checkpoint.parent.mkdir()
    checkpoint.write_bytes(b"")
    os.utime(evaluation, ns=(10**18, 10**18))
    os.utime(checkpoint, ns=(2 * 10**18, 2 * 10**18))
    assert not evaluates_last_checkpoint(tmp_path, averaged=True)  # the run trained on (or anew) after it
    os.utime(evaluation, ns=(3 * 10**18, 3 * 10**18))
    assert evaluates_last_checkpoint(tmp_path, averaged=True)


def test_keep_from_old_card_holds_what_still_describes_the_new_graph(tmp_path):
    old = {"onnx_sha256": "a" * 64, "lifting": {"weights_sha256": "c" * 64},
           "training": {"lifting": {"material": "6000 poses"}},
           "metrics": {"pose_2d": 1.0, HELDOUT_3D_KEY: {"pa": {"top1": 97.5}}}}
    cards = {"same": ("a" * 64, "c" * 64), "other-graph": ("b" * 64, "c" * 64), "other-lifter": ("b" * 64, "d" * 64)}
    for name, (graph, lifter) in cards.items():
        (tmp_path / name).mkdir()
        (tmp_path / name / CARD_NAME).write_text(json.dumps({
            "onnx_sha256": graph, "lifting": {"weights_sha256": lifter}, "training": {"command": "x"},
            "metrics": {"pose_2d": 2.0}}))
    assert keep_from_old_card(tmp_path / "same", old) == ["training.lifting", f"metrics.{HELDOUT_3D_KEY}"]
    card = json.loads((tmp_path / "same" / CARD_NAME).read_text())
    assert card["metrics"] == {"pose_2d": 2.0, HELDOUT_3D_KEY: {"pa": {"top1": 97.5}}}
    assert card["training"] == {"command": "x", "lifting": {"material": "6000 poses"}}
    # Another graph: its own 3D figures are still to be measured; the same lifter was still made that way.
    assert keep_from_old_card(tmp_path / "other-graph", old) == ["training.lifting"]
    assert json.loads((tmp_path / "other-graph" / CARD_NAME).read_text())["metrics"] == {"pose_2d": 2.0}
    assert keep_from_old_card(tmp_path / "other-lifter", old) == []
    assert "lifting" not in json.loads((tmp_path / "other-lifter" / CARD_NAME).read_text())["training"]
    # A card without a lifter keeps nothing of the kind.
    (tmp_path / "plain").mkdir()
    (tmp_path / "plain" / CARD_NAME).write_text(json.dumps({"onnx_sha256": "e" * 64, "training": {}, "metrics": {}}))
    assert keep_from_old_card(tmp_path / "plain", {"onnx_sha256": "f" * 64, "training": {}, "metrics": {}}) == []
