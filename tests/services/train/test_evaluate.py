import json

import numpy as np
import pytest

from scripts.toydata import base_poses
from services.train import evaluate, evaluation, predictors
from services.train.data import resolve_shards
from services.train.export import export_model
from services.train.labels import read_labels
from shared import crops, sources
from shared.camera import apply_affine, box_to_crop_affine, normalisation_box
from shared.errors import DataSourceError, InvalidInputError
from shared.skeleton import JOINT_INDEX
from shared.sources import read_id_list
from tests.support import REPO


def test_evaluation_known_answer_top1_oracle_and_classes():
    rng = np.random.default_rng(0)
    gt_2d, gt_3d = rng.uniform(0, 220, (2, 14, 2)), rng.normal(0, 300, (2, 14, 3))
    visible = np.ones((2, 14), bool)
    visible[0, JOINT_INDEX["head_top"]] = False
    out = {"poses_2d": np.stack([gt_2d + [3.0, 4.0], gt_2d], axis=1),      # hypothesis 0: 5 px off
           "poses_3d": np.stack([gt_3d + [30.0, 40.0, 0.0], gt_3d], axis=1),  # 50 mm off, a translation
           "class_ids": np.array([[2, 1], [1, 2]]), "scores": np.array([[0.6, 0.4], [0.7, 0.3]])}
    ev = evaluation.Evaluation()
    ev.add(out, gt_2d, visible, gt_3d, gt_class=np.array([1, 1]))
    s = ev.summary()
    assert s["samples"] == 2 and s["k"] == 2
    assert s["pose_2d_px"]["top1"]["all"] == pytest.approx(5.0)
    assert s["pose_2d_px"]["oracle"]["all"] == pytest.approx(0.0)
    assert np.isfinite(s["pose_2d_px"]["top1"]["head"])  # the second person's head is visible
    assert s["mpjpe_mm"] == pytest.approx({"top1": 50.0, "oracle": 0.0})
    assert s["pa_mpjpe_mm"]["top1"] == pytest.approx(0.0, abs=1e-6)
    assert s["class_accuracy"] == pytest.approx({"top1": 0.5, "top_k": 1.0})
    # Every top-1 joint 5 px off, none lost; swapping a side would move joints tens of px off.
    assert s["pose_2d_profile"] == pytest.approx({"median": 5.0, "p90": 5.0, "gross_share": 0.0,
                                                  "gross_error_share": 0.0, "sides_oracle": 5.0})
    ev1 = evaluation.Evaluation(k=1)  # the oracle may only pick the first hypothesis
    ev1.add(out, gt_2d, visible, gt_3d)
    assert ev1.summary()["pose_2d_px"]["oracle"]["all"] == pytest.approx(5.0)


def test_blazepose_landmarks_map_to_lsp_known_answer():
    # Runs without mediapipe: the mapping is plain numpy.
    lm = np.full((33, 2), -1000.0)  # landmarks the mapping must not use (hands, feet, mouth, inner eyes)
    named = {"r_shoulder": (100, 100), "l_shoulder": (140, 100), "r_elbow": (90, 130), "l_elbow": (150, 130),
             "r_wrist": (85, 160), "l_wrist": (155, 160), "r_hip": (108, 160), "l_hip": (132, 160),
             "r_knee": (106, 190), "l_knee": (134, 190), "r_ankle": (104, 215), "l_ankle": (136, 215)}
    blaze = {"r_shoulder": 12, "l_shoulder": 11, "r_elbow": 14, "l_elbow": 13, "r_wrist": 16, "l_wrist": 15,
             "r_hip": 24, "l_hip": 23, "r_knee": 26, "l_knee": 25, "r_ankle": 28, "l_ankle": 27}
    for name, xy in named.items():
        lm[blaze[name]] = xy
    lm[0] = (120, 85)  # nose
    lm[[2, 5, 7, 8]] = [(125, 78), (115, 78), (132, 82), (108, 82)]  # l/r eye, l/r ear: mean (120, 80)
    lsp = predictors.blazepose_to_lsp(lm)
    assert lsp.shape == (14, 2)
    for name, xy in named.items():
        assert lsp[JOINT_INDEX[name]] == pytest.approx(xy)
    assert lsp[JOINT_INDEX["neck"]] == pytest.approx((120, 100))
    # Face point F = (120, 80) is 20 px above the shoulder midpoint; the shoulders are 40 px apart:
    # rise = max(0.6 * 20, 0.35 * 40) = 14 px above F.
    assert lsp[JOINT_INDEX["head_top"]] == pytest.approx((120, 66))
    batch = predictors.blazepose_to_lsp(np.stack([lm, lm + 5.0]))
    assert batch.shape == (2, 14, 2) and batch[1] == pytest.approx(lsp + 5.0)
    with pytest.raises(InvalidInputError, match="landmarks"):
        predictors.blazepose_to_lsp(lm[:17])


def test_trained_model_beats_the_mean_pose_baseline(trained_run):
    result, settings = trained_run
    shards = resolve_shards(settings.shards)
    labels = read_labels(shards, "train", settings.val_fraction)
    baseline = predictors.MeanPosePredictor(labels.poses_2d.mean(0), labels.poses_3d.mean(0))
    model = predictors.TorchPredictor.from_checkpoint(result.checkpoint)
    base = evaluation.evaluate_shards(baseline, shards, "val", settings.val_fraction, batch_size=16)
    ours = evaluation.evaluate_shards(model, shards, "val", settings.val_fraction, batch_size=16)
    assert base["samples"] == ours["samples"] == result.val["samples"]
    assert ours["pose_2d_px"]["top1"]["all"] < base["pose_2d_px"]["top1"]["all"]
    assert ours["mpjpe_mm"]["top1"] < base["mpjpe_mm"]["top1"]
    assert ours["class_accuracy"]["top1"] == pytest.approx(result.val["class_accuracy"]["top1"])


def _pool():
    """Two real images holding the same 2D pose at different positions and scales."""
    pose = base_poses()[1][:, [0, 2]] * np.array([1.0, -1.0]) / 10.0  # x and -z (image y down), 0.1 px/mm
    placed = [2.0 * pose + [150.0, 420.0], 0.7 * pose + [90.0, 200.0]]
    images = []
    for size, p in zip([(460, 300), (260, 180)], placed):
        im = np.zeros(size + (3,), np.uint8)
        for u, v in np.round(p).astype(int):
            im[v - 1:v + 2, u - 1:u + 2] = 255
        images.append(im)
    crop_pose = apply_affine(pose, box_to_crop_affine(*normalisation_box(pose)))
    pool = sources.Pool(poses=np.stack(placed).astype(np.float32), visible=np.ones((2, 14), bool),
                        image_index=np.array([0, 1]), mirrored=np.zeros(2, bool), images=images,
                        ids=["toy/a", "toy/b"])
    return pool, crop_pose


def test_pool_crops_map_the_ground_truth_into_the_220_frame():
    pool, crop_pose = _pool()
    for i in range(2):
        crop, gt = crops.crop_pool_entry(pool, i)
        assert crop.shape == (220, 220, 3)
        np.testing.assert_allclose(gt, crop_pose, atol=1e-3)  # the box is similarity-invariant
        u, v = np.round(gt[JOINT_INDEX["head_top"]]).astype(int)
        assert crop[v, u].max() > 60  # the drawn joint is where the mapped ground truth says


def test_pool_entries_become_rgb_network_inputs_and_the_refused_ones_are_counted():
    pool, crop_pose = _pool()
    pool.visible[1, 1:] = False  # one visible joint: no box
    images, gts, vis, skipped = crops.crop_pool_entries(pool, [0, 1])
    assert images.shape == (1, 3, 220, 220) and images.dtype == np.float32 and skipped == 1
    crop, gt = crops.crop_pool_entry(pool, 0)
    np.testing.assert_array_equal(images[0], crop[:, :, ::-1].transpose(2, 0, 1))  # BGR -> RGB, channels first
    np.testing.assert_array_equal(gts[0], gt)
    assert vis.tolist() == [pool.visible[0].tolist()]
    images, gts, vis, skipped = crops.crop_pool_entries(pool, [1])
    assert (images.shape, gts.shape, vis.shape, skipped) == ((0, 3, 220, 220), (0, 14, 2), (0, 14), 1)


def test_pool_evaluation_with_include_ids():
    pool, crop_pose = _pool()
    exact = predictors.MeanPosePredictor(crop_pose, np.zeros((14, 3)))
    s = evaluation.evaluate_pool(exact, pool)
    assert s["samples"] == 2 and s["pose_2d_px"]["top1"]["all"] == pytest.approx(0.0, abs=1e-3)
    assert "mpjpe_mm" not in s  # no 3D ground truth in a 2D image set
    assert evaluation.evaluate_pool(exact, pool, include_ids={"toy/b", "other/x"})["samples"] == 1
    with pytest.raises(InvalidInputError, match="none of the 1 requested ids"):
        evaluation.evaluate_pool(exact, pool, include_ids={"lspet/im00001"})


def test_id_lists_are_read_as_a_list_or_an_ids_object(tmp_path):
    (tmp_path / "a.json").write_text(json.dumps(["x", "y"]))
    (tmp_path / "b.json").write_text(json.dumps({"source": "lspet", "ids": ["z"]}))
    (tmp_path / "c.json").write_text(json.dumps({"ids": [1, 2]}))
    assert read_id_list(tmp_path / "a.json") == {"x", "y"}
    assert read_id_list(tmp_path / "b.json") == {"z"}
    with pytest.raises(DataSourceError):
        read_id_list(tmp_path / "c.json")
    assert read_id_list(REPO / "recipes" / "default" / "val_ids.json")


def test_run_eval_onnx_checkpoint_and_baseline_on_shards(trained_run, tmp_path):
    result, settings = trained_run
    export_model(result.checkpoint, tmp_path / "model")
    report = evaluate.run_eval(model_dir=tmp_path / "model", checkpoint=result.checkpoint, baseline=True,
                               shards=settings.shards, val_fraction=settings.val_fraction,
                               out=tmp_path / "eval.json", batch_size=16)
    names = list(report["results"])
    assert [n.split("/", 1)[1].split(":")[0] for n in names] == ["onnx", "torch", "mean-pose"]
    onnx_res, torch_res, base = (report["results"][n] for n in names)
    # The shipped graph and the checkpoint are one model.
    assert onnx_res["pose_2d_px"]["top1"]["all"] == pytest.approx(torch_res["pose_2d_px"]["top1"]["all"], abs=1e-3)
    assert base["k"] == 1 and base["pose_2d_px"]["top1"]["all"] == base["pose_2d_px"]["oracle"]["all"]
    assert json.loads((tmp_path / "eval.json").read_text())["results"].keys() == report["results"].keys()
    assert "best-of-4" in report["table"] and "mean-pose" in report["table"]


def test_run_eval_needs_something_to_evaluate(toy_shards):
    with pytest.raises(InvalidInputError, match="nothing to evaluate"):
        evaluate.run_eval(shards=[toy_shards])


@pytest.mark.skipif(not hasattr(sources, "load_pool"), reason="shared.sources.load_pool not written yet")
def test_run_eval_on_the_in_repo_lsp_sample(trained_run, tmp_path):
    result, _ = trained_run
    export_model(result.checkpoint, tmp_path / "model")
    ids = tmp_path / "ids.json"
    ids.write_text(json.dumps({"ids": []}))
    folder = REPO / "data" / "sample" / "lspet-sample"
    pool = sources.load_pool([("lsp", folder)], mirror=False)
    ids.write_text(json.dumps(list(pool.ids[:20])))
    report = evaluate.run_eval(model_dir=tmp_path / "model", lsp=folder, include_ids=ids)
    (res,) = report["results"].values()
    assert res["samples"] + res["skipped"]["too_few_visible_joints"] == 20
    assert 0 < res["pose_2d_px"]["top1"]["all"] < 220
    # Every photo but those 20 (the held-out set's complement, as for the pool photos).
    rest = evaluate.run_eval(model_dir=tmp_path / "model", lsp=folder, exclude_ids=ids)
    (res,) = rest["results"].values()
    assert res["samples"] + res["skipped"]["too_few_visible_joints"] == len(pool.ids) - 20
    assert res["pool_stats"]["lspet-sample/excluded"] == 20
    first5 = tmp_path / "first5.json"
    first5.write_text(json.dumps(list(pool.ids[:5])))
    both = evaluate.run_eval(model_dir=tmp_path / "model", lsp=folder, include_ids=ids, exclude_ids=first5)
    (res,) = both["results"].values()
    assert res["samples"] + res["skipped"]["too_few_visible_joints"] == 15
    with pytest.raises(InvalidInputError, match="LSP folder"):
        evaluate.run_eval(model_dir=tmp_path / "model", shards=[folder], exclude_ids=ids)


def test_the_baseline_can_come_from_shards_it_is_not_evaluated_on(toy_shards):
    folder = REPO / "data" / "sample" / "lspet-sample"
    report = evaluate.run_eval(baseline=True, baseline_shards=[toy_shards], lsp=folder)
    (name,) = report["results"]  # the photos only: no pass over the shards' val split
    assert name == "lsp:lspet-sample/mean-pose"
    labels = read_labels(resolve_shards([toy_shards]), "train", 0.05)
    pool = sources.load_pool([("lsp", folder)], mirror=False)
    reference = evaluation.evaluate_pool(predictors.MeanPosePredictor(labels.poses_2d.mean(0), labels.poses_3d.mean(0)),
                                       pool)
    assert report["results"][name]["pose_2d_px"] == reference["pose_2d_px"]


def test_a_model_folder_with_weights_gives_the_baseline_its_training_mean_pose(trained_run, tmp_path):
    result, settings = trained_run
    folder = REPO / "data" / "sample" / "lspet-sample"
    export_model(result.checkpoint, tmp_path / "model", weights=True)
    got = evaluate.run_eval(model_dir=tmp_path / "model", baseline=True, lsp=folder)["results"]
    want = evaluate.run_eval(checkpoint=result.checkpoint, baseline=True, lsp=folder)["results"]
    name = "lsp:lspet-sample/mean-pose"
    assert got[name]["pose_2d_px"] == want[name]["pose_2d_px"]
    # Shards given for the baseline win; a model folder without weights needs them.
    from_shards = evaluate.run_eval(model_dir=tmp_path / "model", baseline=True, baseline_shards=settings.shards,
                                    val_fraction=settings.val_fraction, lsp=folder)["results"]
    for which in ("top1", "oracle"):  # the same training split's mean, computed again
        assert from_shards[name]["pose_2d_px"][which] == pytest.approx(want[name]["pose_2d_px"][which])
    export_model(result.checkpoint, tmp_path / "model")
    with pytest.raises(InvalidInputError, match="mean-pose baseline"):
        evaluate.run_eval(model_dir=tmp_path / "model", baseline=True, lsp=folder)


def test_table_columns_line_up_for_long_names():
    from services.train.evaluation import format_table

    groups = {g: 10.0 for g in ("feet", "knees", "hips", "hands", "elbows", "shoulders", "head", "all")}
    summary = {"samples": 5, "k": 50, "pose_2d_px": {"top1": groups, "oracle": groups}, "mpjpe_mm": {"top1": 1.0}}
    lines = format_table({"lsp:lspet/onnx:" + "x" * 60: summary, "short": summary}).splitlines()
    head, rows = lines[1], lines[3:]
    assert len(rows) == 4 and all(len(r) == len(head) for r in rows)
    assert "elbows shoulders" in " ".join(head.split())
