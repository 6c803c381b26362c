"""The held-out-subject 3D evaluation on a tiny shard, with known answers for every figure."""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from services.synth.local import main as synth_main
from services.train.__main__ import main as train_main
from services.train.heldout import (REFERENCE, TRAINING_MEAN, check_held_out, fixed_answers, format_heldout_table,
                                    library_poses, read_heldout_labels, score_answers, upright_pose)
from shared.errors import InvalidInputError
from shared.metrics import pa_mpjpe
from shared.pose3d import ALIGNMENTS
from shared.shards import decode_jpeg, iter_shard, list_shards
from shared.skeleton import JOINT_INDEX, torso_centre
from scripts.fixture_model import MEAN, STD, build_model_dir, make_params
from tests.services.synth.heldout_support import (INCLUDED_IDS, LSP_FIXTURE, STANDING, build_tiny_heldout,
                                                  write_h36m_subject)

ALL_14 = list(range(14))


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    """The tiny held-out shard of S9 (3 poses), and a training subject S1 that holds only the standing pose."""
    root = tmp_path_factory.mktemp("heldout")
    made = build_tiny_heldout(root)
    made["training_subject"] = write_h36m_subject(root / "train_h36m" / "S1.npz", {"directions_1": STANDING})
    return made


def test_known_answers_a_pose_itself_a_similar_copy_and_a_shift(tiny):
    truth = read_heldout_labels(tiny["shard"])
    gt = truth.pose_3d
    rot = Rotation.from_euler("zyx", [20, 70, -35], degrees=True).as_matrix()
    copy = 0.6 * gt @ rot.T + 300.0
    shifted = gt + np.array([0.0, 0.0, 10.0])
    p2 = truth.pose_2d[:, None]
    report = score_answers({"self": (gt[:, None], p2), "copy": (copy[:, None], p2),
                            "shifted": (shifted[:, None], p2 + 1.0)}, truth, reference="self")
    r = report["results"]
    for name in ALIGNMENTS:
        assert r["self"][name]["top1"]["all"] == pytest.approx(0.0, abs=1e-6)
    assert r["copy"]["pa_mpjpe"]["top1"]["all"] == pytest.approx(0.0, abs=1e-4)
    assert r["copy"]["mpjpe_pelvis"]["top1"]["all"] > 50
    assert r["shifted"]["mpjpe_torso"]["top1"]["all"] == pytest.approx(10.0)
    assert r["copy"]["pa_mpjpe_13_top1"] == pytest.approx(0.0, abs=1e-4)
    assert r["shifted"]["mpjpe_pelvis"]["top1"]["all"] == pytest.approx(0.0, abs=1e-6)
    assert r["shifted"]["pose_2d_px"] == pytest.approx(np.sqrt(2.0)) and r["self"]["pose_2d_px"] == 0.0
    # The global rotation: none for the pose itself and its shift, the copy's own for the copy.
    assert max(r["self"]["rotation_top1"].values()) == pytest.approx(0.0, abs=1e-4)
    assert r["shifted"]["rotation_top1"]["mpjpe_rigid"] == pytest.approx(0.0, abs=1e-6)
    assert r["copy"]["rotation_top1"]["whole"] == pytest.approx(np.degrees(Rotation.from_matrix(rot).magnitude()))
    assert r["copy"]["rotation_top1"]["mpjpe_rigid"] > 10
    assert "MPJPE rigidly aligned" in format_heldout_table(report)
    paired = report["paired"]["shifted"]
    assert paired["mpjpe_torso"]["mean_difference"] == pytest.approx(10.0)
    assert paired["mpjpe_torso"]["standard_error"] == pytest.approx(0.0, abs=1e-9)
    assert paired["mpjpe_torso"]["share_won"] == 0.0 and "self" not in report["paired"]


def test_the_upright_pose_stands_facing_the_camera(tiny):
    pose_3d, pose_2d = upright_pose(library_poses([("h36m", tiny["training_subject"])]))
    assert np.abs(torso_centre(pose_3d)).max() < 1e-9
    j = JOINT_INDEX
    assert pose_3d[j["head_top"], 1] < pose_3d[j["neck"], 1] < pose_3d[j["r_hip"], 1] < pose_3d[j["r_ankle"], 1]
    assert pose_3d[j["l_hip"], 0] > pose_3d[j["r_hip"], 0]  # the person's left on the picture's right
    assert np.allclose(pose_3d[:, 2], pose_3d[:, 2].mean(), atol=70)  # a flat front, hands aside
    assert pa_mpjpe(pose_3d, STANDING, ALL_14) < 1e-6
    assert 0 <= pose_2d.min() and pose_2d.max() <= 220


def fixture_answers(shard_dir) -> np.ndarray:
    """What the fixture model answers for each image of the shard, worked out in numpy: (N, K, 14, 3) mm."""
    params = make_params(20)
    answers = []
    for shard in list_shards(shard_dir):
        for _, jpeg, _ in iter_shard(shard):
            rgb = decode_jpeg(jpeg)[:, :, ::-1].astype(np.float64)
            pooled = ((rgb - np.array(MEAN)) / np.array(STD)).mean(axis=(0, 1))
            order = np.argsort(-(pooled @ params["weight"] + params["bias"]), kind="stable")
            answers.append(params["poses_3d"][order])
    return np.array(answers, np.float64)


def pelvis_mpjpe(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    hips = [JOINT_INDEX["r_hip"], JOINT_INDEX["l_hip"]]
    return np.linalg.norm((pred - pred[..., hips, :].mean(-2, keepdims=True))
                          - (gt - gt[..., hips, :].mean(-2, keepdims=True)), axis=-1).mean(-1)


def test_the_eval_step_on_the_tiny_shard_gives_the_figures_worked_out_by_hand(tiny, tmp_path, capsys):
    model = build_model_dir(tmp_path / "model")
    out = tmp_path / "heldout.json"
    code = train_main(["eval", "--model", str(model), "--heldout-3d", str(tiny["shard"]),
                       "--upright-mocap", f"h36m:{tiny['training_subject']}", "--baseline-shards", str(tiny["shard"]),
                       "--val-fraction", "0", "--heldout-3d-out", str(out), "--device", "cpu"])
    assert code == 0
    printed = capsys.readouterr().out
    assert "3D on the held-out subject: 3 images" in printed and REFERENCE in printed
    report = json.loads(out.read_text())
    truth = read_heldout_labels(tiny["shard"])
    gt = truth.pose_3d
    results = {name.split(":")[0]: s for name, s in report["results"].items()}
    # The upright pose: the standing pose, so PA 0 on the image of that pose; hand-computed on the others.
    upright = results[REFERENCE]["per_sample_top1"]["pa_mpjpe"]
    standing = [m == "h36m/S9/directions_1" for m in truth.mocap_ids]
    expected = [pa_mpjpe(STANDING, g, ALL_14) for g in gt]
    assert upright == pytest.approx(expected, abs=2e-3) and min(np.array(upright)[standing]) < 2e-3
    # The training mean pose: the mean of the three labels (val fraction 0: all of them are training).
    mean_err = np.linalg.norm(gt.mean(0) - gt, axis=-1).mean(-1)
    assert results[TRAINING_MEAN]["per_sample_top1"]["mpjpe_torso"] == pytest.approx(mean_err, abs=2e-3)
    # The fixture model: its class poses chosen by the mean colour of each image.
    answers = fixture_answers(tiny["shard"])
    onnx = results["onnx"]
    assert onnx["k"] == 20
    torso = np.linalg.norm(answers[:, 0] - gt, axis=-1).mean()
    assert onnx["mpjpe_torso"]["top1"]["all"] == pytest.approx(torso, abs=1e-3)
    assert onnx["mpjpe_pelvis"]["best_of_all"]["all"] == pytest.approx(pelvis_mpjpe(answers, gt[:, None]).min(1).mean(),
                                                                        abs=1e-3)
    pa_all = np.array([[pa_mpjpe(a, g, ALL_14) for a in hyps] for hyps, g in zip(answers, gt)])
    assert onnx["pa_mpjpe"]["top1"]["all"] == pytest.approx(pa_all[:, 0].mean(), abs=1e-3)
    pa_13 = np.mean([pa_mpjpe(a[0], g, [j for j in ALL_14 if j != JOINT_INDEX["neck"]]) for a, g in zip(answers, gt)])
    assert onnx["pa_mpjpe_13_top1"] == pytest.approx(pa_13, abs=1e-3)
    assert onnx["pa_mpjpe"]["best_of_5"]["all"] == pytest.approx(pa_all[:, :5].min(1).mean(), abs=1e-3)
    assert onnx["pa_mpjpe"]["by_rank"] == pytest.approx(pa_all[:, :5].mean(0), abs=1e-3)
    assert onnx["pa_mpjpe"]["best_rank"] == pytest.approx((pa_all.argmin(1) + 1).mean())
    diff = pa_all[:, 0] - np.array(expected)
    paired = report["paired"][next(n for n in report["results"] if n.startswith("onnx"))]["pa_mpjpe"]
    assert paired["mean_difference"] == pytest.approx(diff.mean(), abs=2e-3)
    assert paired["standard_error"] == pytest.approx(diff.std(ddof=1) / np.sqrt(3), abs=2e-3)
    assert paired["share_won"] == pytest.approx(np.mean(diff < 0))


def test_nothing_to_evaluate_is_a_clear_error(tiny, capsys):
    assert train_main(["eval", "--heldout-3d", str(tiny["shard"])]) == 2
    assert "nothing to evaluate" in capsys.readouterr().err


def test_the_leak_check_passes_clean_training_and_names_each_leak(tiny, tmp_path):
    truth = read_heldout_labels(tiny["shard"])
    subject = ("h36m", tiny["subject"])
    counts = check_held_out(truth, subject, [("h36m", tiny["training_subject"])], [], set(INCLUDED_IDS))
    assert counts["heldout_samples"] == 3
    with pytest.raises(InvalidInputError, match="holds the held-out subject"):
        check_held_out(truth, subject, [("h36m", tiny["subject"].parent)])
    with pytest.raises(InvalidInputError, match="shows the held-out subject"):
        check_held_out(truth, subject, training_shards=[tiny["shard"]])
    with pytest.raises(InvalidInputError, match="outside the held-out list"):
        check_held_out(truth, subject, photo_ids=set(INCLUDED_IDS[:1]))
    clean, leaky = tmp_path / "clean", tmp_path / "leaky"
    for out, extra in ((clean, ["--exclude-ids", str(tiny["ids"])]), (leaky, [])):
        assert synth_main(["--mocap", f"h36m:{tiny['training_subject']}", "--images", f"lsp:{LSP_FIXTURE}",
                           "--num-poses", "1", "--views-per-pose", "4", "--seed", "3", "--out", str(out), *extra]) == 0
    assert check_held_out(truth, subject, training_shards=[clean])["training_samples"] == 4
    with pytest.raises(InvalidInputError, match="uses held-out photos"):
        check_held_out(truth, subject, training_shards=[leaky])


def test_fixed_answers_repeat_one_pose_for_every_image():
    p3, p2 = fixed_answers(STANDING, np.zeros((14, 2)), 4)
    assert p3.shape == (4, 1, 14, 3) and p2.shape == (4, 1, 14, 2) and np.array_equal(p3[3, 0], STANDING)
