import json

import numpy as np
import pytest
import torch
from pydantic import ValidationError

from services.train.checkpoint import load_checkpoint, resume_settings
from services.train.fit import fit, lr_factor
from shared.errors import DataSourceError, InvalidInputError
from tests.services.train.conftest import TOY_CLASSES, toy_settings


def _logged(run_dir):
    return [json.loads(line) for line in (run_dir / "metrics.jsonl").read_text().splitlines()]


def test_loss_falls_and_validation_beats_chance(trained_run):
    result, settings = trained_run
    steps = [r for r in _logged(settings.run_dir) if "loss" in r and "val" not in r]
    assert [r["step"] for r in steps] == list(range(2, 17, 2))
    assert steps[-1]["loss"] < 0.5 * steps[0]["loss"]
    assert result.num_classes == TOY_CLASSES
    val = result.val
    assert val["samples"] > 0
    assert val["class_accuracy"]["top1"] > 2.0 / TOY_CLASSES  # chance is 1/K
    assert 0.0 <= val["pose_2d_px"]["oracle"]["all"] <= val["pose_2d_px"]["top1"]["all"] < 220.0
    assert 0.0 <= val["mpjpe_mm"]["oracle"] <= val["mpjpe_mm"]["top1"]
    assert set(val["pose_2d_px"]["top1"]) >= {"feet", "knees", "hips", "hands", "elbows", "shoulders", "head"}


def test_resume_continues_from_the_same_step_with_the_same_state(toy_shards, tmp_path):
    common = dict(max_steps=6, flip_prob=0.5, roll_prob=0.5, checkpoint_every=3)
    fit(toy_settings(toy_shards, tmp_path / "a", **common))
    cut = fit(toy_settings(toy_shards, tmp_path / "b", **{**common, "max_steps": 3}))
    assert (cut.start_step, cut.step) == (0, 3)
    assert load_checkpoint(tmp_path / "b")["step"] == 3

    with open(tmp_path / "b" / "metrics.jsonl", "a") as f:  # as if killed after logging past the checkpoint
        f.write(json.dumps({"step": 4, "loss": 9.0}) + '\n{"step": 5, "lo')
    resumed = fit(resume_settings(tmp_path / "b", {"max_steps": 6}), resume=True)
    assert (resumed.start_step, resumed.step) == (3, 6)
    logged = [(r["step"], r["loss"]) for r in _logged(tmp_path / "b") if "loss" in r and "val" not in r]
    assert [step for step, _ in logged] == [2, 3, 4, 6]  # log_every=2, plus the last step of the cut run
    assert 9.0 not in [loss for _, loss in logged]  # the killed run's record of step 4 is redone, not kept
    # Same optimiser state, RNG and data position: the weights equal the uninterrupted run's.
    a, b = load_checkpoint(tmp_path / "a")["model"], load_checkpoint(tmp_path / "b")["model"]
    for name in a:
        torch.testing.assert_close(b[name], a[name], rtol=1e-5, atol=1e-6, msg=name)


def test_each_step_is_validated_once_when_the_last_step_is_an_eval_step(toy_shards, tmp_path):
    fit(toy_settings(toy_shards, tmp_path / "run", max_steps=4, eval_every=2))
    assert [r["step"] for r in _logged(tmp_path / "run") if "val" in r] == [2, 4]


def test_a_finished_run_is_not_overwritten_and_locked_settings_stay(trained_run):
    _, settings = trained_run
    with pytest.raises(InvalidInputError, match="--resume"):
        fit(settings)
    with pytest.raises(InvalidInputError, match="num_classes"):
        resume_settings(settings.run_dir, {"num_classes": 7})


def test_k_larger_than_the_training_set_is_a_clear_error(toy_shards, tmp_path):
    with pytest.raises(InvalidInputError, match="K = 500 pose classes but only"):
        fit(toy_settings(toy_shards, tmp_path / "r", num_classes=500))


def test_empty_shard_directory_is_a_clear_error(tmp_path):
    (tmp_path / "empty").mkdir()
    with pytest.raises(DataSourceError, match="holds no"):
        fit(toy_settings(tmp_path / "empty", tmp_path / "r"))


def test_lr_schedule_warms_up_then_decays_to_the_floor():
    assert lr_factor(0, 4, 100) == pytest.approx(0.25)
    assert lr_factor(4, 4, 100) == pytest.approx(1.0)
    assert lr_factor(100, 4, 100) == pytest.approx(0.01)
    assert lr_factor(10_000, 4, 100) == pytest.approx(0.01)


def test_classes_are_fitted_on_poses_rolled_like_training(toy_shards):
    import numpy as np

    from services.train.augment import Augment
    from services.train.data import resolve_shards
    from services.train.labels import read_labels
    from services.train.fit import rolled_labels
    from shared.camera import roll_view

    labels = read_labels(resolve_shards([toy_shards]), "all")
    same_3d, same_2d = rolled_labels(labels, Augment(), seed=0)
    assert same_3d is labels.poses_3d and same_2d is labels.poses_2d
    p3, p2 = rolled_labels(labels, Augment(roll_prob=0.5), seed=0)
    moved = np.flatnonzero(np.abs(p3 - labels.poses_3d).max(axis=(1, 2)) > 1e-3)
    assert 0.3 * len(p3) < len(moved) < 0.7 * len(p3)
    # Each rolled label is the camera roll of the original (lengths kept, 2D re-normalised).
    np.testing.assert_allclose(np.linalg.norm(p3, axis=2), np.linalg.norm(labels.poses_3d, axis=2), atol=1e-3)
    i = int(moved[0])
    angle = np.degrees(np.arctan2(*(np.cross(labels.poses_3d[i, 0, :2], p3[i, 0, :2]),
                                    np.dot(labels.poses_3d[i, 0, :2], p3[i, 0, :2]))))
    want_2d, want_3d, _ = roll_view(labels.poses_2d[i], labels.poses_3d[i], float(angle))
    np.testing.assert_allclose(p3[i], want_3d, atol=1e-2)
    np.testing.assert_allclose(p2[i], want_2d, atol=1e-2)


def test_init_from_starts_from_the_run_weights_and_classes(trained_run, toy_shards, tmp_path):
    import numpy as np

    from services.train.data import resolve_shards

    _, base = trained_run
    one_shard = resolve_shards([toy_shards])[0]
    # lr ~ 0: the fine-tuned weights stay those of the run it started from.
    tuned = fit(toy_settings(one_shard, tmp_path / "tuned", init_from=base.run_dir, num_classes=99, lr=1e-12,
                             max_steps=2, weight_decay=0.0))
    ckpt, init = load_checkpoint(tmp_path / "tuned"), load_checkpoint(base.run_dir)
    assert tuned.num_classes == TOY_CLASSES and ckpt["step"] == 2
    np.testing.assert_array_equal(ckpt["classes"]["means_3d"], init["classes"]["means_3d"])
    assert ckpt["init_from"]["step"] == init["step"] and ckpt["init_from"]["path"] == str(base.run_dir)
    weights = [name for name in init["model"] if "running_" not in name and "num_batches" not in name]
    assert weights
    for name in weights:  # (batch-norm statistics do move: they do not depend on lr)
        torch.testing.assert_close(ckpt["model"][name], init["model"][name], rtol=1e-5, atol=1e-6, msg=name)
    assert ckpt["settings"]["shards"] == [str(one_shard)]
    assert [m["path"] for m in ckpt["manifests"]] == [str(one_shard.parent / "manifest.json")]  # its folder's
    with pytest.raises(InvalidInputError, match="head"):
        fit(toy_settings(toy_shards, tmp_path / "bad", init_from=base.run_dir, head="regressor"))
    with pytest.raises(DataSourceError):
        fit(toy_settings(toy_shards, tmp_path / "bad2", init_from=tmp_path / "nothing"))


def test_a_run_grows_a_context_path_backbone_blocks_and_a_refinement_onto_a_network_with_fewer(toy_shards, tmp_path):
    from services.train.models import GROWABLE

    base = fit(toy_settings(toy_shards, tmp_path / "base", head="hybrid", max_steps=4))
    # lr ~ 0: the weights it had stay, and the new parts are there at their identity start.
    fit(toy_settings(toy_shards, tmp_path / "still", head="hybrid", context_blocks=2, backbone_blocks=1,
                     global_context=1, refine_blocks=2, init_from=base.run_dir, lr=1e-12, max_steps=1,
                     weight_decay=0.0))
    init, still = load_checkpoint(base.run_dir), load_checkpoint(tmp_path / "still")
    assert [still[part] for part in GROWABLE] == [2, 1, 1, 2] and [init[part] for part in GROWABLE] == [0] * 4
    new = [k for k in still["model"] if k not in init["model"]]
    assert {k.split(".")[0] for k in new} == {"joints", "blocks"}
    assert all(k.startswith(tuple(GROWABLE.values())) for k in new)
    for name in (n for n in init["model"] if "running_" not in n and "num_batches" not in n):
        torch.testing.assert_close(still["model"][name], init["model"][name], rtol=1e-5, atol=1e-6, msg=name)
    out, embedding = GROWABLE["context_blocks"] + "2.weight", GROWABLE["global_context"] + "weight"
    refined = GROWABLE["refine_blocks"] + "3.weight"  # the refinement's output, after its 1x1 and 2 dilated
    gains = [k for k in new if k.startswith("blocks.") and k.endswith("body.2.weight")]  # each block's last BN
    assert len(gains) == 3 and all(still["model"][k].abs().max() < 1e-9 for k in [out, embedding, refined, *gains])
    # At a real lr the path, the embedding's map and the refinement learn.
    grown = fit(toy_settings(toy_shards, tmp_path / "grown", head="hybrid", context_blocks=2, global_context=1,
                             refine_blocks=2, init_from=base.run_dir, max_steps=4))
    assert all(load_checkpoint(grown.checkpoint)["model"][k].abs().max() > 1e-4 for k in (out, embedding, refined))
    # A path is grown from none, never reshaped; a resumed run keeps its own.
    with pytest.raises(InvalidInputError, match="context_blocks 2 but this run asks for 3"):
        fit(toy_settings(toy_shards, tmp_path / "reshaped", head="hybrid", context_blocks=3, global_context=1,
                         refine_blocks=2, init_from=grown.run_dir))
    with pytest.raises(InvalidInputError, match="global_context 1 but this run asks for 0"):
        fit(toy_settings(toy_shards, tmp_path / "dropped", head="hybrid", context_blocks=2, refine_blocks=2,
                         init_from=grown.run_dir))
    with pytest.raises(InvalidInputError, match="refine_blocks 2 but this run asks for 1"):
        fit(toy_settings(toy_shards, tmp_path / "shortened", head="hybrid", context_blocks=2, global_context=1,
                         refine_blocks=1, init_from=grown.run_dir))
    # Backbone blocks may be appended after those there (each at its identity start), not taken away.
    fit(toy_settings(toy_shards, tmp_path / "deeper", head="hybrid", context_blocks=2, backbone_blocks=3,
                     global_context=1, refine_blocks=2, init_from=tmp_path / "still", lr=1e-12, max_steps=1,
                     weight_decay=0.0))
    deeper = load_checkpoint(tmp_path / "deeper")
    appended = sorted(k for k in deeper["model"] if k not in still["model"])
    assert {k.split(".")[2] for k in appended} == {"1", "2"}  # blocks.TAP.INDEX...: after block 0
    assert all(k.startswith(GROWABLE["backbone_blocks"]) for k in appended)
    assert all(deeper["model"][k].abs().max() < 1e-9 for k in appended if k.endswith("body.2.weight"))
    for name in (n for n in still["model"] if "running_" not in n and "num_batches" not in n):
        torch.testing.assert_close(deeper["model"][name], still["model"][name], rtol=1e-5, atol=1e-6, msg=name)
    with pytest.raises(InvalidInputError, match="backbone_blocks 3 but this run asks for 2"):
        fit(toy_settings(toy_shards, tmp_path / "shallower", head="hybrid", context_blocks=2, backbone_blocks=2,
                         init_from=tmp_path / "deeper"))
    with pytest.raises(InvalidInputError, match="context_blocks"):
        resume_settings(grown.run_dir, {"context_blocks": 1})
    with pytest.raises(InvalidInputError, match="backbone_blocks"):
        resume_settings(grown.run_dir, {"backbone_blocks": 1})
    with pytest.raises(ValidationError, match="hybrid"):  # refused before any work, not when the net is built
        toy_settings(toy_shards, tmp_path / "classifier", head="classifier", context_blocks=2)
    with pytest.raises(ValidationError, match="global_context belongs to the hybrid"):
        toy_settings(toy_shards, tmp_path / "classifier", head="classifier", global_context=1)
    with pytest.raises(ValidationError, match="refine_blocks belongs to the hybrid"):
        toy_settings(toy_shards, tmp_path / "classifier", head="classifier", refine_blocks=1)


def test_one_hot_soft_targets_train_exactly_like_hard_labels(toy_shards, tmp_path):
    # The toy set has no lifted photo, so every soft target is one-hot: the same loss, the same weights.
    common = dict(max_steps=3)
    fit(toy_settings(toy_shards, tmp_path / "hard", **common))
    fit(toy_settings(toy_shards, tmp_path / "soft", soft_label_px=4.0, **common))
    a, b = load_checkpoint(tmp_path / "hard")["model"], load_checkpoint(tmp_path / "soft")["model"]
    for name in a:
        torch.testing.assert_close(b[name], a[name], rtol=1e-5, atol=1e-6, msg=name)


def test_joint_l1_known_answer_counts_the_visible_joints_only():
    from services.train.losses import joint_l1

    target = torch.zeros(1, 14, 2)
    pred = torch.zeros(1, 14, 2)
    pred[0, 0] = torch.tensor([22.0, -11.0])  # |du| + |dv| = 33 px = 0.15 of the box
    pred[0, 1] = torch.tensor([220.0, 220.0])  # invisible: not counted
    visible = torch.ones(1, 14, dtype=torch.bool)
    visible[0, 1] = False
    assert float(joint_l1(pred, target, visible)) == pytest.approx(0.15 / 13)
    assert float(joint_l1(pred, target, torch.zeros(1, 14, dtype=torch.bool))) == 0.0


def test_hybrid_run_trains_its_2d_branch_and_exports_both_answers(toy_shards, tmp_path):
    from services.train.export import export_model

    result = fit(toy_settings(toy_shards, tmp_path / "hybrid", head="hybrid", max_steps=24))
    steps = [r for r in _logged(tmp_path / "hybrid") if "joint_l1" in r]
    assert len(steps) == 12 and all(0.0 < r["joint_l1"] < 2.0 for r in steps)
    assert sum(r["joint_l1"] for r in steps[-3:]) < sum(r["joint_l1"] for r in steps[:3])
    val = result.val
    assert val["class_accuracy"]["top1"] > 1.0 / TOY_CLASSES
    # Every hypothesis answers the one 2D pose, so the best of k is the top one.
    assert val["pose_2d_px"]["oracle"]["all"] == pytest.approx(val["pose_2d_px"]["top1"]["all"])
    refined = export_model(result.checkpoint, tmp_path / "refined")
    classes = export_model(result.checkpoint, tmp_path / "classes", refine=False)
    assert refined["head"] == classes["head"] == "hybrid" and refined["top_k"] == TOY_CLASSES
    assert "branch" in refined["answer"]["pose_2d"] and classes["answer"]["pose_2d"] == "the class mean"
    assert refined["version"] != classes["version"]
    flipped = export_model(result.checkpoint, tmp_path / "flipped", flip=True)
    assert flipped["test_time_flip"] and not refined["test_time_flip"]
    # The zoom as served: 220 x 1.15 = 253 px rounded to an even side, 252 (onnxruntime agreeing with torch).
    zoomed = export_model(result.checkpoint, tmp_path / "zoomed", flip=True, zoom=1.15)
    assert zoomed["test_time_zoom"] == 252 / 220 and refined["test_time_zoom"] == 1.0


def test_heatmap_ce_known_answers():
    from services.train.losses import heatmap_ce

    visible = torch.ones(1, 14, dtype=torch.bool)
    target = torch.full((1, 14, 2), 110.0)
    # A uniform heatmap scores log(h w), wherever the target lies.
    assert float(heatmap_ce(torch.zeros(1, 14, 4, 5), target, visible)) == pytest.approx(np.log(20), rel=1e-6)
    # A target on a cell centre with a narrow Gaussian is that one cell: the cross-entropy is -log p of it.
    # 4 x 4 cells of 55 px: cell (row 1, column 2) has its centre at u = 137.5, v = 82.5 px.
    target[0, :] = torch.tensor([137.5, 82.5])
    h = torch.zeros(1, 14, 4, 4)
    h[..., 1, 2] = 3.0
    want = -np.log(np.exp(3.0) / (np.exp(3.0) + 15))
    assert float(heatmap_ce(h, target, visible, sigma_cells=0.05)) == pytest.approx(want, rel=1e-5)
    # Against the brute-force sum for a broad Gaussian and random scores, counting the visible joints
    # inside the box only.
    torch.manual_seed(0)
    h = torch.randn(2, 14, 3, 4)
    target = torch.rand(2, 14, 2) * 220
    target[0, 3] = torch.tensor([-5.0, 100.0])  # visible but outside the box: not counted
    visible = torch.rand(2, 14) > 0.3
    visible[0, 3] = True
    total, n = 0.0, 0
    for b in range(2):
        for j in range(14):
            if not visible[b, j] or j == 3 and b == 0:
                continue
            logp = torch.log_softmax(h[b, j].flatten(), 0)
            q = torch.tensor([np.exp(-(((c + 0.5) * 55 - float(target[b, j, 0])) ** 2 / 55 ** 2
                                       + ((r + 0.5) * 220 / 3 - float(target[b, j, 1])) ** 2 / (220 / 3) ** 2)
                                     / (2 * 1.5 ** 2)) for r in range(3) for c in range(4)])
            total += float(-(q / q.sum() * logp).sum())
            n += 1
    assert float(heatmap_ce(h, target, visible, sigma_cells=1.5)) == pytest.approx(total / n, rel=1e-5)
    assert float(heatmap_ce(h, target, torch.zeros(2, 14, dtype=torch.bool))) == 0.0


def test_the_heatmap_loss_joins_the_hybrid_loss_when_weighted(toy_shards, tmp_path):
    from services.train.data import ShardStream, make_loader, resolve_shards
    from services.train.checkpoint import graph_from_checkpoint
    from services.train.losses import batch_loss, heatmap_ce

    result = fit(toy_settings(toy_shards, tmp_path / "hybrid", head="hybrid", max_steps=2, heatmap_weight=0.5))
    assert result.last_log["heatmap_ce"] > 0  # logged beside the loss
    graph, classes = graph_from_checkpoint(load_checkpoint(result.checkpoint), TOY_CLASSES)
    net = graph.net.eval()
    batch = next(iter(make_loader(ShardStream(resolve_shards([toy_shards]), split="all", classes=classes), 4, 0,
                                    drop_last=False)))
    with torch.no_grad():
        plain, _ = batch_loss(net, "hybrid", batch, torch.device("cpu"))
        weighted, extra = batch_loss(net, "hybrid", batch, torch.device("cpu"), heatmap_weight=0.5)
        _, heatmaps = net(batch["image"].float(), heatmaps=True)
    ce = heatmap_ce(heatmaps, batch["pose_2d"], batch["visible"])
    assert extra["heatmap_ce"] == pytest.approx(float(ce), rel=1e-5)
    assert float(weighted) == pytest.approx(float(plain) + 0.5 * float(ce), rel=1e-5)


def test_validate_runs_the_net_once_per_batch_and_matches_the_two_pass_reference(toy_shards, tmp_path):
    from services.train.data import ShardStream, make_loader, resolve_shards
    from services.train.evaluation import evaluate_batches
    from services.train.predictors import TorchPredictor
    from services.train.checkpoint import graph_from_checkpoint
    from services.train.evaluation import validate
    from services.train.losses import batch_loss

    result = fit(toy_settings(toy_shards, tmp_path / "hybrid", head="hybrid", max_steps=4))
    ckpt = load_checkpoint(result.checkpoint)
    graph, classes = graph_from_checkpoint(ckpt, TOY_CLASSES)
    net = graph.net.eval()
    stream = ShardStream(resolve_shards([toy_shards]), split="val", val_fraction=0.2, classes=classes)
    batches = list(make_loader(stream, 8, 0, drop_last=False))
    assert len(batches) > 1
    calls = []
    hook = net.register_forward_hook(lambda *_: calls.append(1))
    got = validate(net, classes, batches, torch.device("cpu"), max_batches=len(batches), top_k=TOY_CLASSES)
    assert len(calls) == len(batches)
    hook.remove()
    # The reference: the loss and the answers each from their own forward pass.
    with torch.no_grad():
        losses = [float(batch_loss(net, "hybrid", b, torch.device("cpu"))[0]) for b in batches]
    want = evaluate_batches(TorchPredictor(graph), batches, with_classes=True)
    assert got["loss"] == pytest.approx(sum(losses) / len(losses), rel=1e-5)
    assert got["samples"] == want["samples"] > 0
    assert got["pose_2d_px"]["top1"]["all"] == pytest.approx(want["pose_2d_px"]["top1"]["all"], rel=1e-5)
    assert got["mpjpe_mm"] == pytest.approx(want["mpjpe_mm"], rel=1e-5)
    assert got["class_accuracy"] == want["class_accuracy"]


def test_precision_resolves_to_an_autocast_dtype(monkeypatch):
    from services.train.runtime import resolve_precision

    cpu = torch.device("cpu")
    assert resolve_precision("fp32", cpu) is None
    assert resolve_precision("bf16", cpu) is torch.bfloat16
    for avx512_bf16, amx, want in ((False, False, None), (True, False, torch.bfloat16), (False, True, torch.bfloat16)):
        monkeypatch.setattr(torch.cpu, "_is_avx512_bf16_supported", lambda v=avx512_bf16: v, raising=False)
        monkeypatch.setattr(torch.cpu, "_is_amx_tile_supported", lambda v=amx: v, raising=False)
        assert resolve_precision("auto", cpu) is want


def test_bf16_autocast_loss_is_float32_and_close_to_the_float32_loss(trained_run, toy_shards):
    from services.train.data import ShardStream, make_loader, resolve_shards
    from services.train.checkpoint import graph_from_checkpoint
    from services.train.losses import batch_loss
    from services.train.models import build_model

    _, classes = graph_from_checkpoint(load_checkpoint(trained_run[0].checkpoint), TOY_CLASSES)
    torch.manual_seed(0)
    net = build_model("compact", "hybrid", TOY_CLASSES).eval()
    stream = ShardStream(resolve_shards([toy_shards]), split="all", val_fraction=0.2, classes=classes)
    batch = next(iter(make_loader(stream, 8, 0, drop_last=False)))
    cpu = torch.device("cpu")
    full, _ = batch_loss(net, "hybrid", batch, cpu)
    mixed, extra = batch_loss(net, "hybrid", batch, cpu, autocast=torch.bfloat16)
    assert mixed.dtype == torch.float32 and mixed.requires_grad
    # bfloat16 keeps 8 significant bits: the losses agree to about a percent, not to float32's 1e-6.
    assert float(mixed.detach()) == pytest.approx(float(full.detach()), rel=0.02)
    assert float(mixed.detach()) != float(full.detach())  # the forward pass did run in bfloat16
    mixed.backward()
    assert all(p.grad.dtype == torch.float32 for p in net.parameters() if p.grad is not None)


def test_a_bf16_run_logs_its_precision_and_learns(toy_shards, tmp_path):
    fit(toy_settings(toy_shards, tmp_path / "bf16", head="hybrid", max_steps=16, precision="bf16"))
    steps = [r for r in _logged(tmp_path / "bf16") if "joint_l1" in r]
    assert {r["precision"] for r in steps} == {"bf16"}
    assert steps[-1]["loss"] < steps[0]["loss"]
