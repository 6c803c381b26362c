import json

import numpy as np
import pytest

from services.train import lift
from services.train.classes import load_classes
from shared.crops import crop_pool_entry
from shared.errors import InvalidInputError
from shared.shards import decode_jpeg, iter_shard, list_shards
from shared.skeleton import EVAL_JOINTS
from shared.sources import load_pool
from tests.support import REPO

SAMPLE = REPO / "data" / "sample" / "lspet-sample"


def test_lift_labels_pick_the_best_fitting_class_and_fill_invisible_joints(trained_run):
    classes = load_classes(trained_run[1].run_dir / "classes.npz")
    rng = np.random.default_rng(0)
    poses = classes.means_2d[[2, 0, 3]] + rng.normal(0, 1.0, (3, 14, 2)).astype(np.float32)
    visible = np.ones((3, 14), bool)
    visible[1, 4] = False
    poses[1, 4] = -500.0  # an invisible joint, wherever the annotation put it
    labels, fit, filled, poses_3d = lift.lift_labels(poses, visible, classes)
    assert labels.tolist() == [2, 0, 3]
    # The fit is the mean visible error over the evaluated joints, as brute force gives it.
    want = np.linalg.norm(poses[0] - classes.means_2d[2], axis=1)[list(EVAL_JOINTS)].mean()
    assert fit[0] == pytest.approx(want, rel=1e-5)
    np.testing.assert_array_equal(filled[1, 4], classes.means_2d[0, 4])
    np.testing.assert_array_equal(filled[0], poses[0])
    np.testing.assert_array_equal(poses_3d, classes.means_3d[[2, 0, 3]])


def test_lift_writes_evaluation_crops_with_class_labels_and_leaves_held_out_ids_out(trained_run, tmp_path):
    run_dir = trained_run[1].run_dir
    held_out = ["lspet-sample/im00001", "lspet-sample/im00002"]
    (tmp_path / "held_out.json").write_text(json.dumps(held_out))
    out = tmp_path / "lifted"
    manifest = lift.lift([("lsp", SAMPLE)], run_dir, out, tmp_path / "held_out.json", shard_size=100)
    pool = load_pool([("lsp", SAMPLE)], mirror=False, exclude_ids=set(held_out))
    usable = lift.usable_entries(pool)
    assert manifest["counts"]["images"] == len(usable) and len(list_shards(out)) == -(-len(usable) // 100)
    samples = [s for shard in list_shards(out) for s in iter_shard(shard)]
    assert len(samples) == len(usable)
    sources = [label["source_ids"][0] for _, _, label in samples]
    assert not set(sources) & set(held_out)
    # A sample is the evaluation crop of its photo, labelled with its best-fitting class.
    key, jpeg, label = samples[5]
    i = pool.ids.index(label["source_ids"][0])
    crop, gt = crop_pool_entry(pool, i)
    assert np.abs(decode_jpeg(jpeg).astype(int) - crop).mean() < 6  # JPEG noise only
    classes = load_classes(run_dir / "classes.npz")
    want, fit, _, _ = lift.lift_labels(gt[None], pool.visible[i][None], classes)
    assert label["lifted"]["class"] == int(want[0]) and label["lifted"]["fit_px"] == pytest.approx(fit[0], abs=1e-3)
    np.testing.assert_allclose(label["pose_3d"], classes.means_3d[want[0]], atol=1e-3)
    # Rerunning the same spec keeps the shards; another classes file may not share the folder.
    before = {p.name: p.stat().st_mtime_ns for p in list_shards(out)}
    lift.lift([("lsp", SAMPLE)], run_dir, out, tmp_path / "held_out.json", shard_size=100)
    assert {p.name: p.stat().st_mtime_ns for p in list_shards(out)} == before
    with pytest.raises(InvalidInputError):
        lift.lift([("lsp", SAMPLE)], run_dir, out, None, shard_size=100)


def test_lift_bad_input(trained_run, tmp_path):
    with pytest.raises(InvalidInputError):
        lift.lift([("lsp", SAMPLE)], trained_run[1].run_dir, tmp_path / "x", shard_size=0)
    from shared.errors import DataSourceError

    with pytest.raises(DataSourceError):
        lift.lift([("lsp", SAMPLE)], tmp_path / "no-such-run", tmp_path / "y")


def test_lifted_photos_get_soft_targets_and_synthetic_samples_one_hot(trained_run, toy_shards, tmp_path):
    from services.train.data import ShardStream, resolve_shards
    from shared.clustering import soft_class_targets

    run_dir = trained_run[1].run_dir
    n_lifted = lift.lift([("lsp", SAMPLE)], run_dir, tmp_path / "lifted", shard_size=100)["counts"]["images"]
    classes = load_classes(run_dir / "classes.npz")
    shards = resolve_shards([tmp_path / "lifted", resolve_shards([toy_shards])[0]])
    items = list(ShardStream(shards, "all", classes=classes, soft_label_px=4.0))  # in shard order
    real, toy = items[:n_lifted], items[n_lifted:]
    assert len(real) == n_lifted and toy
    for x in real[:5]:
        want = soft_class_targets(x["pose_2d"].numpy(), x["visible"].numpy(), classes, 4.0)
        np.testing.assert_allclose(x["target"].numpy(), want, rtol=1e-6)
    assert any(float(x["target"].max()) < 0.99 for x in real)  # shared among near-equal classes
    for x in toy:  # synthetic samples keep their one class
        assert float(x["target"][int(x["label"])]) == 1.0 and float(x["target"].sum()) == 1.0
    with pytest.raises(InvalidInputError):
        ShardStream(shards, "all", classes=classes, soft_label_px=-1.0)


def test_lift_reads_the_classes_of_a_checkpoint_file_like_those_of_its_run(trained_run, tmp_path):
    run_dir = trained_run[1].run_dir
    from_run, path = lift.read_classes(run_dir)
    from_ckpt, ckpt_path = lift.read_classes(run_dir / "checkpoint.pt")
    assert path == run_dir / "classes.npz" and ckpt_path == run_dir / "checkpoint.pt"
    for field in ("means_3d", "means_2d", "counts"):
        np.testing.assert_allclose(getattr(from_ckpt, field), getattr(from_run, field), rtol=1e-6)
    a = lift.lift([("lsp", SAMPLE)], run_dir, tmp_path / "a", shard_size=100)
    b = lift.lift([("lsp", SAMPLE)], run_dir / "checkpoint.pt", tmp_path / "b", shard_size=100)
    labels = [[label["lifted"]["class"] for _, _, label in iter_shard(s)] for s in list_shards(tmp_path / "a")]
    assert labels == [[label["lifted"]["class"] for _, _, label in iter_shard(s)] for s in list_shards(tmp_path / "b")]
    assert a["counts"] == b["counts"]


def test_lift_fix_sides_swaps_the_groups_the_model_answers_swapped(trained_run, tmp_path, monkeypatch):
    from services.train.predictors import OnnxPredictor
    from shared.crops import crop_pool_entries
    from services.train.export import export_model
    from shared.metrics import side_swap_gain
    from shared.skeleton import SIDE_GROUPS, swap_sides

    run_dir, model = trained_run[1].run_dir, tmp_path / "model"
    export_model(trained_run[0].checkpoint, model)
    pool = load_pool([("lsp", SAMPLE)], mirror=False)
    entries = lift.usable_entries(pool)
    images, gts, vis, _ = crop_pool_entries(pool, entries)
    answer = OnnxPredictor(model).predict(images)["poses_2d"][:, 0]
    gains = {g: side_swap_gain(answer, gts, vis, g) for g in SIDE_GROUPS}
    ranked = np.sort(np.concatenate(list(gains.values())))
    ranked = ranked[ranked > 0]
    mid = len(ranked) // 2
    margin = float(ranked[mid - 1] + ranked[mid]) / 2  # halfway between two positive gains: some groups swap
    assert len(ranked) >= 2 and ranked[mid] - ranked[mid - 1] > 1e-3
    manifest = lift.lift([("lsp", SAMPLE)], run_dir, tmp_path / "lifted", shard_size=100,
                         fix_sides=model, fix_sides_px=margin)
    want = {g: gains[g] > margin for g in SIDE_GROUPS}
    assert manifest["counts"]["sides_swapped"] == {g: int(m.sum()) for g, m in want.items()}
    assert 0 < sum(manifest["counts"]["sides_swapped"].values()) < 2 * len(entries)
    samples = [label for shard in list_shards(tmp_path / "lifted") for _, _, label in iter_shard(shard)]
    assert len(samples) == len(entries)
    for n, label in enumerate(samples):
        assert label["source_ids"] == [pool.ids[entries[n]]]
        groups = [g for g in SIDE_GROUPS if want[g][n]]
        assert label["lifted"].get("sides_swapped", []) == groups
        gt, v = gts[n], vis[n]
        for g in groups:
            gt, v = swap_sides(gt, g), swap_sides(v, g, axis=-1)
        assert label["visibility"] == v.astype(int).tolist()
        np.testing.assert_allclose(np.asarray(label["pose_2d"])[v], gt[v], atol=1e-3)
    # A rerun of the finished lift answers its manifest without asking the model again.
    def no_model_pass(*args, **kwargs):
        raise AssertionError("a finished lift asked the model again")
    monkeypatch.setattr(lift, "sides_to_swap", no_model_pass)
    assert lift.lift([("lsp", SAMPLE)], run_dir, tmp_path / "lifted", shard_size=100,
                     fix_sides=model, fix_sides_px=margin) == manifest
    with pytest.raises(InvalidInputError, match="fix-sides-px"):
        lift.lift([("lsp", SAMPLE)], run_dir, tmp_path / "bad", fix_sides=model, fix_sides_px=0.0)
