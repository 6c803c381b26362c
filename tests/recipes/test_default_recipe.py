"""The default recipe builds CLI commands that the real parsers accept, in the documented order."""

import json
import re
import shutil
import signal
import subprocess

import pytest
import torch

from recipes.default import recipe
from services.train import fit as fit_module
from services.train.__main__ import build_parser, main as train_main
from services.train.config import Settings
from services.train.fit import fit, load_checkpoint, save_atomic, weights_only
from tests.services.train.conftest import toy_settings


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
    assert lift_args["fix_sides"] is None  # the recipe's stage 2 lifts the annotations as they are
    n = cfg["finetune"]["synthetic_shards"]
    assert tune_args["init_from"] == tmp_path / "train"
    assert tune_args["shards"] == [tmp_path / "lifted"] + [tmp_path / "shards" / f"shard-{i:05d}.tar" for i in range(n)]
    assert tune_args["lr"] == cfg["finetune"]["lr"] and tune_args["num_classes"] == cfg["fit"]["num_classes"]
    # A run with a checkpoint resumes instead, when it was started with the config's settings.
    write_checkpoint_of(tune_args)
    recipe.finetune(cfg, tmp_path)
    assert commands[-1] == ["fit", "--resume", "--run-dir", str(tmp_path / "finetune")]


def write_checkpoint_of(fit_args: dict) -> None:
    """A checkpoint (its settings only) of the run that parsed ``fit`` arguments start, in its run dir."""
    settings = Settings(**{k: v for k, v in fit_args.items() if k not in ("command", "resume")})
    settings.run_dir.mkdir(parents=True, exist_ok=True)
    torch.save({"format": fit_module.CHECKPOINT_FORMAT, "settings": settings.model_dump(mode="json")},
               settings.run_dir / "checkpoint.pt")


def test_a_run_started_with_other_settings_is_not_resumed_under_the_new_config(tmp_path, commands):
    cfg = json.loads(recipe.CONFIG.read_text())
    recipe.fit(cfg, tmp_path)
    write_checkpoint_of(vars(build_parser().parse_args(commands.pop())))
    run_dir = tmp_path / "train"
    before = (run_dir / "checkpoint.pt").read_bytes()
    lr, seed = cfg["fit"]["lr"], cfg["fit"]["seed"]
    cfg["fit"] = {**cfg["fit"], "lr": lr / 2, "seed": seed + 1}
    with pytest.raises(SystemExit, match=re.escape(f"lr: {lr!r} in the run, {lr / 2!r} now; "
                                                   f"seed: {seed!r} in the run, {seed + 1!r} now")):
        recipe.fit(cfg, tmp_path)
    assert commands == [] and (run_dir / "checkpoint.pt").read_bytes() == before  # nothing ran, nothing lost


def test_the_shipped_run_is_one_the_recipe_evaluates():
    cfg = json.loads(recipe.CONFIG.read_text())
    assert cfg["ship"] in recipe.RUNS and set(cfg["model_ids"]) == set(recipe.RUNS)


@pytest.mark.parametrize("flip_test,test_zoom", [(False, 1.0), (True, 1.05)])
def test_exports_pass_the_flip_the_zoom_and_the_class_means_variant(tmp_path, commands, flip_test, test_zoom):
    cfg = {**json.loads(recipe.CONFIG.read_text()), "flip_test": flip_test, "test_zoom": test_zoom}
    for name in ("model", "classes"):  # what the (not run) export command would have written
        (tmp_path / name).mkdir()
        (tmp_path / name / "model.json").write_text('{"training": {}}')
    recipe.export_run(cfg, tmp_path, tmp_path / "model", "finetune")
    recipe.export_run(cfg, tmp_path, tmp_path / "classes", "finetune", refine=False)
    shipped, classes = (vars(build_parser().parse_args(c)) for c in commands)
    assert shipped["flip"] is classes["flip"] is flip_test
    assert shipped["zoom"] == classes["zoom"] == test_zoom
    assert shipped["refine"] and not classes["refine"]
    assert shipped["checkpoint"] == tmp_path / "finetune" and shipped["model_id"] == cfg["model_ids"]["finetune"]
    assert classes["model_id"] == shipped["model_id"] + "-class-means"
    assert shipped["metrics"] == classes["metrics"] == tmp_path / "card_metrics_finetune.json"
    for name in ("model", "classes"):
        assert json.loads((tmp_path / name / "model.json").read_text())["training"]["reproduce"] == recipe.REPRODUCE


def test_the_export_step_ships_the_torch_weights_with_the_model(tmp_path, commands, monkeypatch):
    model_dir = tmp_path / "models" / "default"
    model_dir.mkdir(parents=True)
    (model_dir / "model.json").write_text('{"training": {}}')  # what the (not run) export would have written
    monkeypatch.setattr(recipe, "MODEL_DIR", model_dir)
    recipe.main(["export", "--root", str(tmp_path)])
    (shipped,) = (vars(build_parser().parse_args(c)) for c in commands)
    assert shipped["out"] == model_dir and shipped["weights"]
    # The evaluation's exports (scratch folders) do not carry them.
    recipe.export_run(json.loads(recipe.CONFIG.read_text()), tmp_path, model_dir, "finetune")
    assert not vars(build_parser().parse_args(commands[-1]))["weights"]


def test_reexport_serves_the_shipped_weights_as_the_config_says_and_records_the_step(tmp_path, monkeypatch):
    cfg = {**json.loads(recipe.CONFIG.read_text()), "flip_test": True, "test_zoom": 1.05}
    model_dir = tmp_path / "models" / "default"
    model_dir.mkdir(parents=True)
    key = "lsp:lspet/onnx:the-model"
    card = {"id": "the-model", "version": "abc123", "metrics": {key: {"pose_2d_px": {"top1": {"all": 21.5}}}},
            "training": {"reproduce": ["python -m recipes.default.recipe all"]}}
    (model_dir / "model.json").write_text(json.dumps(card))
    monkeypatch.setattr(recipe, "MODEL_DIR", model_dir)
    ran = []

    def run(cmd):  # an export writes its card, an eval its results
        args = vars(build_parser().parse_args(cmd[3:]))
        ran.append(args)
        if args["command"] == "export":
            args["out"].mkdir(parents=True, exist_ok=True)
            (args["out"] / "model.json").write_text(json.dumps({**card, "training": {}}))
        else:
            args["out"].write_text(json.dumps({"results": {key: {"pose_2d_px": {"top1": {"all": 21.1}}}}}))

    monkeypatch.setattr(recipe, "run", run)
    assert recipe.reexport(cfg, tmp_path) == {"from": 21.5, "to": 21.1}
    scratch, evaluation, shipped = ran
    base = tmp_path / "reexport-abc123"
    assert [a["command"] for a in ran] == ["export", "eval", "export"]
    assert scratch["checkpoint"] == shipped["checkpoint"] == model_dir / "weights.pt"
    assert scratch["out"] == base / "model" and scratch["flip"] and scratch["zoom"] == 1.05
    assert scratch["weights"]  # the mean pose of the evaluation's baseline comes from them
    assert evaluation["model"] == base / "model" and evaluation["baseline"]
    assert shipped["out"] == model_dir and shipped["weights"] and shipped["metrics"] == base / "eval.json"
    assert shipped["zoom"] == 1.05 and shipped["model_id"] == "the-model"
    reproduce = json.loads((model_dir / "model.json").read_text())["training"]["reproduce"]
    step = f"python -m recipes.default.recipe reexport  # from version abc123, at commit {recipe.repo_commit()}"
    assert reproduce == [*card["training"]["reproduce"], step]
    assert "reexport" in recipe.EXTRA_STEPS and "reexport" not in recipe.STEPS


SWEEP = {"fit_steps": 40, "finetune_steps": 30, "candidates": [
    {"name": "compact-k500", "arch": "compact", "num_classes": 500},
    {"name": "alexnet-k1000", "arch": "alexnet", "num_classes": 1000, "fit_steps": 5, "finetune_steps": 4}]}
#: The 13-joint top-1 error the stand-in evaluation gives each exported model folder (px); best of k: 5 px less.
ERRORS = {"model": {"compact-k500": 33.0, "alexnet-k1000": 31.0}, "model_classes": {"compact-k500": 41.0,
                                                                                       "alexnet-k1000": 45.0}}


def test_sweep_takes_each_candidate_through_both_stages_and_ranks_them_on_the_real_photos(tmp_path, monkeypatch):
    cfg = {**json.loads(recipe.CONFIG.read_text()), "sweep": SWEEP}
    (tmp_path / "shards").mkdir()
    for i in range(8):
        (tmp_path / "shards" / f"shard-{i:05d}.tar").write_bytes(b"")
    ran = []

    def run(cmd):  # parse every command as the CLI would; an export writes its card, an eval its results
        args = vars(build_parser().parse_args(cmd[3:]))
        ran.append(args)
        if args["command"] == "export":
            args["out"].mkdir(parents=True)
            (args["out"] / "model.json").write_text('{"training": {}}')
        if args["command"] == "eval":
            error = ERRORS[args["model"].name][args["model"].parent.name]
            pose = {"top1": {"all": error}, "oracle": {"all": error - 5.0}}
            args["out"].write_text(json.dumps({"results": {f"lsp:lspet/onnx:{args['model']}": {"pose_2d_px": pose}}}))

    monkeypatch.setattr(recipe, "run", run)
    rows = recipe.sweep(cfg, tmp_path)
    assert [r["name"] for r in rows] == ["alexnet-k1000", "compact-k500"]  # the lowest top-1 error first
    assert rows[0] | {"top1_px": 31.0, "class_means_top1_px": 45.0, "class_means_best_of_k_px": 40.0} == rows[0]
    assert (rows[0]["fit_steps"], rows[0]["finetune_steps"], rows[1]["fit_steps"]) == (5, 4, 40)
    assert json.loads((tmp_path / "sweep" / "summary.json").read_text()) == rows

    assert [a["command"] for a in ran] == ["fit", "lift", "fit", "export", "eval", "export", "eval"] * 2
    for cand, steps, commands in zip(SWEEP["candidates"], ((40, 30), (5, 4)), (ran[:7], ran[7:])):
        base = tmp_path / "sweep" / cand["name"]
        train, lifted, tune, shipped, _, classes, _ = commands
        for run_args, run_dir, n in ((train, base / "train", steps[0]), (tune, base / "finetune", steps[1])):
            assert run_args["run_dir"] == run_dir and run_args["arch"] == cand["arch"]
            assert run_args["num_classes"] == cand["num_classes"]
            assert run_args["max_steps"] == run_args["decay_steps"] == run_args["eval_every"] == n
            assert run_args["warmup_steps"] == max(1, n // 10)
        assert train["shards"] == [tmp_path / "shards"] and train["roll_prob"] == cfg["fit"]["roll_prob"]
        assert lifted["classes"] == base / "train" and lifted["out"] == base / "lifted"
        assert tune["init_from"] == base / "train" and tune["shards"][0] == base / "lifted"
        assert tune["lr"] == cfg["finetune"]["lr"] and tune["pose_2d_weight"] == cfg["finetune"]["pose_2d_weight"]
        assert len(tune["shards"]) == 1 + cfg["finetune"]["synthetic_shards"]
        assert shipped["checkpoint"] == classes["checkpoint"] == base / "finetune"
        assert shipped["refine"] and not classes["refine"] and shipped["flip"] is cfg["flip_test"]

    # Run again over finished runs: the runs resume (and stop at once), the evaluations are kept.
    for fit_args in (a for a in ran if a["command"] == "fit"):
        write_checkpoint_of(fit_args)
    ran.clear()
    assert recipe.sweep(cfg, tmp_path) == rows
    assert [a["command"] for a in ran] == ["fit", "lift", "fit"] * 2
    assert all(a["resume"] for a in ran if a["command"] == "fit")


def test_the_sweep_is_a_step_of_its_own_and_its_candidates_are_named_once():
    cfg = json.loads(recipe.CONFIG.read_text())
    assert "sweep" in recipe.EXTRA_STEPS and "sweep" not in recipe.STEPS
    names = [c["name"] for c in cfg["sweep"]["candidates"]]
    assert len(set(names)) == len(names)
    assert {"arch": cfg["fit"]["arch"], "num_classes": cfg["fit"]["num_classes"]} in [
        {k: c[k] for k in ("arch", "num_classes")} for c in cfg["sweep"]["candidates"]]


@pytest.mark.parametrize("after,shipped,rounds,attempt,average,grows", [
    (29.5, True, 0, 1, False, False), (31.5, False, 0, 1, False, False), (29.5, True, 2, 1, False, False),
    (29.5, True, 2, 3, False, False), (30.995, False, 0, 1, False, False), (29.5, True, 0, 1, True, False),
    (31.5, False, 2, 1, True, False), (29.5, True, 0, 1, True, True)])
def test_extend_trains_the_shipped_model_further_and_ships_it_only_when_better(tmp_path, monkeypatch, after,
                                                                               shipped, rounds, attempt, average,
                                                                               grows):
    from services.synth.local import build_parser as synth_parser
    from services.train.models import GROWABLE

    cfg = json.loads(recipe.CONFIG.read_text())
    cfg["extend"] = {**cfg["extend"], "average_with_start": average}
    model_dir = tmp_path / "models" / "default"
    model_dir.mkdir(parents=True)
    # The shipped weights have the parts the config asks for, or (grows) no context path yet.
    parts = {part: cfg["extend"].get(part, 0) for part in GROWABLE} | ({"context_blocks": 0} if grows else {})
    torch.save({"format": fit_module.CHECKPOINT_FORMAT, **parts}, model_dir / "weights.pt")
    average = average and not grows  # a grown network has no start of its own shape to average with
    key = "lsp:lspet/onnx:the-model"
    card = {"id": "the-model", "version": "abc123", "metrics": {key: {"pose_2d_px": {"top1": {"all": 31.0}}}},
            "training": {"reproduce": ["python -m recipes.default.recipe all",
                                       *["python -m recipes.default.recipe extend  # from version x"] * rounds]}}
    (model_dir / "model.json").write_text(json.dumps(card))
    monkeypatch.setattr(recipe, "MODEL_DIR", model_dir)
    monkeypatch.setattr(recipe, "CARRY_DIR", tmp_path / "carry")  # none: the round starts afresh
    ran = []

    def run(cmd):  # parse every command as its CLI would; an export writes its card, an eval its results
        if cmd[2] == "services.synth.local":
            ran.append({"command": "synth", **vars(synth_parser().parse_args(cmd[3:]))})
            return
        args = vars(build_parser().parse_args(cmd[3:]))
        ran.append(args)
        if args["command"] == "export":
            args["out"].mkdir(parents=True, exist_ok=True)
            (args["out"] / "model.json").write_text(json.dumps({**card, "training": {}}))
        if args["command"] == "eval":  # the run alone (not averaged) scores 0.25 px worse
            error = after + 0.25 * (args["model"].name == "model-run")
            args["out"].write_text(json.dumps({"results": {key: {"pose_2d_px": {"top1": {"all": error}}}}}))

    monkeypatch.setattr(recipe, "run", run)
    alone = {"run_alone": after + 0.25} if average else {}
    assert recipe.extend(cfg, tmp_path, attempt) == {"from": 31.0, "to": after, "shipped": shipped, **alone}
    # Named by the starting model's version (and the attempt, after the first).
    base = tmp_path / ("extend-abc123" + ("-a3" if attempt == 3 else ""))
    offset = rounds + (attempt - 1) * recipe.ATTEMPT_SEED_STRIDE  # an attempt moves both seeds
    measured = ["average", "export", "eval", "export", "eval"] if average else ["export", "eval"]
    assert [a["command"] for a in ran] == ["synth", "lift", "fit", *measured] + ["export"] * shipped
    if average:  # the run's weights and the start's averaged; the run exported and measured alone beside it
        averaged, run_alone, run_eval = ran.pop(3), ran.pop(3), ran.pop(3)
        assert averaged["checkpoints"] == [base / "finetune", model_dir / "weights.pt"]
        assert averaged["out"] == base / recipe.AVERAGED_NAME
        assert run_alone["checkpoint"] == base / "finetune" and run_alone["out"] == base / "model-run"
        assert not run_alone["weights"] and run_eval["model"] == base / "model-run" and not run_eval["baseline"]
    synth_args, lifted, tune, scratch, evaluation = ran[:5]
    outcome = base / recipe.AVERAGED_NAME if average else base / "finetune"
    assert scratch["checkpoint"] == outcome and all(a["checkpoint"] == outcome for a in ran[5:])  # measured, shipped
    assert synth_args["out"] == base / "shards" and synth_args["views_per_pose"] == cfg["synthesis"]["views_per_pose"]
    assert synth_args["num_poses"] == cfg["extend"]["synthesis"]["num_poses"]
    assert synth_args["seed"] == cfg["extend"]["synthesis"]["seed"] + offset != cfg["synthesis"]["seed"]  # new images
    assert lifted["classes"] == model_dir / "weights.pt" and lifted["out"] == base / "lifted"
    # The starting model's answers correct the pool's swapped sides; fit is not given the lift's field.
    assert lifted["fix_sides"] == model_dir and lifted["fix_sides_px"] == cfg["extend"]["fix_sides_px"] > 0
    assert "fix_sides_px" not in tune
    # A gain within min_gain_px (30.995 against 31.0) is a tie: it does not ship.
    assert cfg["extend"]["min_gain_px"] > 0.005 and "min_gain_px" not in tune
    assert tune["init_from"] == model_dir / "weights.pt" and tune["shards"] == [base / "lifted", base / "shards"]
    assert tune["run_dir"] == base / "finetune" and tune["lr"] == cfg["extend"]["lr"]
    assert tune["max_steps"] == tune["decay_steps"] == cfg["extend"]["max_steps"]
    assert tune["pose_2d_weight"] == cfg["finetune"]["pose_2d_weight"]
    assert tune["context_blocks"] == cfg["extend"]["context_blocks"] > 0  # grown onto the shipped network
    assert tune["backbone_blocks"] == cfg["extend"]["backbone_blocks"] > 0
    assert tune["global_context"] == cfg["extend"]["global_context"] == 1
    assert tune["refine_blocks"] == cfg["extend"]["refine_blocks"] > 0
    assert tune["shift_jitter"] == cfg["extend"]["shift_jitter"] > 0
    # New augmentation draws each round: the lifted photos keep their sample ids from round to round.
    assert tune["seed"] == cfg["extend"]["seed"] + offset
    assert scratch["out"] == base / "model" and scratch["weights"]
    assert evaluation["baseline"] and evaluation["model"] == base / "model" and not evaluation["baseline_shards"]
    reproduce = json.loads((model_dir / "model.json").read_text())["training"]["reproduce"]
    if shipped:
        assert ran[5]["out"] == model_dir and ran[5]["weights"] and ran[5]["metrics"] == base / "eval.json"
        commit = recipe.repo_commit()  # the round's code and config
        head = subprocess.run(["git", "rev-parse", "HEAD"], cwd=recipe.REPO, capture_output=True, text=True).stdout
        assert len(commit.split("+")[0]) == 12 and head.startswith(commit.split("+")[0])
        command = "python -m recipes.default.recipe extend" + (" --attempt 3" if attempt == 3 else "")
        assert reproduce == [*card["training"]["reproduce"], f"{command}  # from version abc123, at commit {commit}"]
    else:
        assert reproduce == card["training"]["reproduce"]
    assert "extend" in recipe.EXTRA_STEPS and "extend" not in recipe.STEPS


@pytest.mark.parametrize("argv", [["fit", "--attempt", "2"], ["extend", "--attempt", "0"], ["all", "--attempt", "3"]])
def test_attempt_is_refused_outside_extend_and_park(argv, capsys):
    with pytest.raises(SystemExit) as exit_:
        recipe.main(argv)
    assert exit_.value.code == 2 and "--attempt" in capsys.readouterr().err


def test_repo_commit_marks_changed_code_but_not_a_replaced_model(tmp_path, monkeypatch):
    def git(*args):
        return subprocess.run(["git", *args], cwd=tmp_path, capture_output=True, text=True, check=True).stdout

    git("init", "-q")
    (tmp_path / recipe.MODEL_PATH).mkdir(parents=True)
    (tmp_path / recipe.MODEL_PATH / "model.json").write_text("{}")
    (tmp_path / "code.py").write_text("x = 1\n")
    git("add", "-A")
    git("-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "start")
    sha = git("rev-parse", "--short=12", "HEAD").strip()
    monkeypatch.setattr(recipe, "REPO", tmp_path)
    assert recipe.repo_commit() == sha
    (tmp_path / recipe.MODEL_PATH / "model.json").write_text('{"version": "new"}')  # an extend round shipped
    assert recipe.repo_commit() == sha
    (tmp_path / "code.py").write_text("x = 2\n")
    assert recipe.repo_commit() == sha + "+changes"


def test_a_parked_round_continues_in_another_checkout_to_the_uninterrupted_runs_weights(tmp_path, monkeypatch,
                                                                                         toy_shards, trained_run):
    model_dir = tmp_path / "models" / "default"
    model_dir.mkdir(parents=True)
    save_atomic(weights_only(load_checkpoint(trained_run[0].checkpoint)), model_dir / "weights.pt")
    toy = toy_settings(toy_shards, tmp_path, max_steps=6, init_from=model_dir / "weights.pt")
    cfg = json.loads(recipe.CONFIG.read_text())  # its round's settings made the toy run's
    cfg["fit"] = toy.model_dump(mode="json", exclude_unset=True, exclude={"shards", "run_dir", "init_from"})
    cfg["finetune"] = {"synthetic_shards": 0}
    cfg["extend"] = {"synthesis": cfg["extend"]["synthesis"], "seed": toy.seed}
    card = {"id": "m", "version": "abc123", "training": {"reproduce": []},
            "metrics": {"lsp:lspet/onnx:m": {"pose_2d_px": {"top1": {"all": 31.0}}}}}
    (model_dir / "model.json").write_text(json.dumps(card))
    monkeypatch.setattr(recipe, "MODEL_DIR", model_dir)
    monkeypatch.setattr(recipe, "CARRY_DIR", tmp_path / "repo" / "carry")

    def round_dir(root):  # a round's data as its synth and lift steps leave them
        base = root / "extend-abc123"
        for folder in recipe.extend_data(base):
            shutil.copytree(toy_shards, folder, dirs_exist_ok=True)
        return base

    def settings(base):
        return toy.model_copy(update={"shards": recipe.extend_data(base), "run_dir": base / "finetune"})

    whole = fit(settings(round_dir(tmp_path / "whole")))
    # Session 1: SIGTERM during step 3 (as `kill` would send it): the run writes its checkpoint and stops.
    calls, batch_loss = [], fit_module.batch_loss

    def terminated_at_step_3(*args, **kwargs):
        calls.append(1)
        if len(calls) == 3:
            signal.raise_signal(signal.SIGTERM)
        return batch_loss(*args, **kwargs)

    monkeypatch.setattr(fit_module, "batch_loss", terminated_at_step_3)
    handler = signal.getsignal(signal.SIGTERM)  # whatever the test process has
    cut = fit(settings(round_dir(tmp_path / "a")))
    monkeypatch.setattr(fit_module, "batch_loss", batch_loss)
    assert cut.stopped and cut.step == load_checkpoint(cut.checkpoint)["step"] == 3
    assert signal.getsignal(signal.SIGTERM) is handler  # given back

    carried = recipe.park(cfg, tmp_path / "a")
    assert carried == recipe.CARRY_DIR / "extend-abc123"
    assert sorted(p.name for p in carried.iterdir()) == sorted([*recipe.RUN_FILES, "carry.json"])
    assert json.loads((carried / "carry.json").read_text())["step"] == 3
    shutil.rmtree(tmp_path / "a")  # the checkout is gone; the carried folder was committed

    # Session 2, another checkout: extend makes the data again and continues the run to its end.
    ran = []

    def run(cmd):
        name = cmd[2] if cmd[2] == "services.synth.local" else cmd[3]
        ran.append(name)
        if name in ("services.synth.local", "lift"):
            round_dir(tmp_path / "b")
        elif name == "fit":
            assert train_main(cmd[3:]) == 0
        elif name == "export":
            out = build_parser().parse_args(cmd[3:]).out
            out.mkdir(parents=True, exist_ok=True)
            (out / "model.json").write_text(json.dumps(card))
        elif name == "eval":
            out = build_parser().parse_args(cmd[3:]).out
            out.write_text(json.dumps({"results": {"lsp:lspet/onnx:m": {"pose_2d_px": {"top1": {"all": 32.0}}}}}))

    monkeypatch.setattr(recipe, "run", run)
    assert recipe.extend(cfg, tmp_path / "b")["shipped"] is False
    assert ran == ["services.synth.local", "lift", "fit", "export", "eval"]
    run_dir = tmp_path / "b" / "extend-abc123" / "finetune"
    resumed = load_checkpoint(run_dir)
    assert resumed["step"] == 6
    assert resumed["settings"]["shards"] == [str(d) for d in recipe.extend_data(run_dir.parent)]  # b's, not a's
    steps = [json.loads(line)["step"] for line in (run_dir / "metrics.jsonl").read_text().splitlines()]
    assert steps == sorted(steps) and steps[0] == 2  # session 1's log, then session 2's
    for name, value in load_checkpoint(whole.checkpoint)["model"].items():
        torch.testing.assert_close(resumed["model"][name], value, rtol=1e-5, atol=1e-6, msg=name)
    assert not carried.exists()  # the round is done: the carried folder goes


def test_an_evaluation_older_than_the_runs_checkpoint_is_stale(tmp_path):
    import os

    evaluation, checkpoint = tmp_path / "eval.json", tmp_path / "finetune" / recipe.RUN_FILES[0]
    assert not recipe.evaluates_last_checkpoint(tmp_path)  # none yet
    evaluation.write_text("{}")
    assert not recipe.evaluates_last_checkpoint(tmp_path)  # of no model
    (tmp_path / "model").mkdir()
    (tmp_path / "model" / "model.json").write_text('{"training": {}}')
    assert recipe.evaluates_last_checkpoint(tmp_path)  # no run to be newer than it
    assert not recipe.evaluates_last_checkpoint(tmp_path, averaged=True)  # of the run alone, not the average
    (tmp_path / "model" / "model.json").write_text('{"training": {"averaged_with": [{"step": 3}]}}')
    assert recipe.evaluates_last_checkpoint(tmp_path, averaged=True)
    assert not recipe.evaluates_last_checkpoint(tmp_path)  # of the average, where the run alone is asked for
    checkpoint.parent.mkdir()
    checkpoint.write_bytes(b"")
    os.utime(evaluation, ns=(10**18, 10**18))
    os.utime(checkpoint, ns=(2 * 10**18, 2 * 10**18))
    assert not recipe.evaluates_last_checkpoint(tmp_path, averaged=True)  # the run trained on (or anew) after it
    os.utime(evaluation, ns=(3 * 10**18, 3 * 10**18))
    assert recipe.evaluates_last_checkpoint(tmp_path, averaged=True)


def test_park_without_a_checkpoint_is_a_clear_error(tmp_path, monkeypatch):
    from shared.errors import DataSourceError

    (tmp_path / "model.json").write_text(json.dumps({"version": "abc123"}))
    monkeypatch.setattr(recipe, "MODEL_DIR", tmp_path)
    monkeypatch.setattr(recipe, "CARRY_DIR", tmp_path / "carry")
    with pytest.raises(DataSourceError, match="no checkpoint"):
        recipe.park({}, tmp_path / "root")
    with pytest.raises(DataSourceError, match="extend-abc123-a2/finetune"):  # an attempt's round, by its folder
        recipe.park({}, tmp_path / "root", attempt=2)
    assert not (tmp_path / "carry").exists()
