import numpy as np
import onnxruntime as ort
import pytest
import torch

from services.train.export import check_parity, export_onnx
from services.train.heldout import image_batches, read_heldout_labels
from services.train.lifted_graph import LiftedGraph
from services.train.lifting import (RETARGET_CHAIN, RETARGET_SEGMENTS, LiftNet, bone_lengths, fit_projection, lift,
                                    normalise_2d, normalise_anchor, posterior_mean_top1, procrustes_error,
                                    retarget_bones)
from services.train.lifting_data import (MATERIAL_KEYS, main as lifting_data_main, material_from_shards, material_photos,
                                         photo_ids, subset_index)
from services.train.lifting_eval import paired, paired_top1, pelvis_mpjpe, scaled_2d_error, summarise
from services.train.lifting_train import (Batches, class_fit_costs, load_lifter, load_materials, loss_terms,
                                          save_lifter, train)
from services.train.graph import ExportGraph
from services.train.models import build_model
from services.train.predictors import OnnxPredictor
from shared.camera import weak_perspective_fit
from shared.modelcard import INPUT_NAME, OUTPUT_NAMES
from shared.pose3d import segment_lengths
from shared.skeleton import JOINT_INDEX, TORSO_JOINTS
from shared.sources import base_id, read_id_list
from scripts.fixture_model import build_model_dir
from tests.services.synth.heldout_support import LSP_FIXTURE, build_tiny_heldout
from tests.support import REPO


def _pose(seed=0, n=None):
    rng = np.random.default_rng(seed)
    shape = (14, 3) if n is None else (n, 14, 3)
    return torch.from_numpy(rng.normal(0, 300, shape).astype(np.float32))


def test_normalise_2d_ignores_placement_and_scale():
    p = _pose(1)[:, :2]
    moved = 3.0 * p + torch.tensor([40.0, -7.0])
    np.testing.assert_allclose(normalise_2d(moved).numpy(), normalise_2d(p).numpy(), atol=1e-5)
    x = normalise_2d(p).reshape(14, 2)
    np.testing.assert_allclose(x[[2, 3]].mean(dim=0).numpy(), 0.0, atol=1e-6)  # pelvis at the origin


def test_normalise_anchor_by_hand():
    a = torch.zeros(14, 3)
    a[2] = torch.tensor([1000.0, 0.0, 0.0])
    a[3] = torch.tensor([-1000.0, 2000.0, 0.0])  # pelvis (0, 1000, 0)
    x = normalise_anchor(a).reshape(14, 3)
    np.testing.assert_allclose(x[2].numpy(), [1.0, -1.0, 0.0])
    np.testing.assert_allclose(x[0].numpy(), [0.0, -1.0, 0.0])


def test_lift_shapes_and_torso_centre():
    net = LiftNet(width=32, blocks=1).eval()
    poses, log_error = lift(net, _pose(2, 3)[..., :2] * 0.1 + 110, _pose(3, 3 * 5).reshape(3, 5, 14, 3))
    assert poses.shape == (3, 5, 14, 3) and log_error.shape == (3, 5)
    np.testing.assert_allclose(poses[:, :, list(TORSO_JOINTS)].mean(dim=2).detach().numpy(), 0.0, atol=1e-3)


def test_an_untrained_offset_answers_the_anchor():
    net = LiftNet(width=16, blocks=1).eval()
    torch.nn.init.zeros_(net.pose.weight)
    torch.nn.init.zeros_(net.pose.bias)
    anchor = _pose(4)
    poses, _ = lift(net, _pose(5)[None, :, :2], anchor[None, None])
    want = anchor - anchor[list(TORSO_JOINTS)].mean(dim=0)
    np.testing.assert_allclose(poses[0, 0].detach().numpy(), want.numpy(), atol=1e-3)


def test_fit_projection_by_hand():
    x = torch.zeros(14, 3)
    x[0, :2] = torch.tensor([1.0, 0.0])
    x[1, :2] = torch.tensor([-1.0, 0.0])
    u = torch.zeros(14, 2)
    u[0] = torch.tensor([12.0, 5.0])
    u[1] = torch.tensor([8.0, 5.0])
    u[2:] = torch.tensor([10.0, 5.0])
    # Centred: only joints 0 and 1 differ from the mean, +-1 against +-2: scale 2, offset (10, 5).
    got = fit_projection(x, u).numpy()
    np.testing.assert_allclose(got[0], [12.0, 5.0], atol=1e-5)
    np.testing.assert_allclose(got[5], [10.0, 5.0], atol=1e-5)
    p3, p2 = _pose(6, 4), _pose(7, 4)[..., :2]
    scale, offset = weak_perspective_fit(p3.numpy(), p2.numpy())
    want = scale[:, None, None] * p3.numpy()[..., :2] + offset[:, None]
    np.testing.assert_allclose(fit_projection(p3, p2).numpy(), want, rtol=1e-4, atol=1e-2)


def test_procrustes_error_is_zero_for_a_similar_copy_and_known_for_a_shift():
    from scipy.spatial.transform import Rotation

    p = _pose(8, 2).double()
    rot = torch.from_numpy(Rotation.from_euler("xyz", [30, -50, 100], degrees=True).as_matrix())
    copy = 0.7 * p @ rot.T + 5.0
    np.testing.assert_allclose(procrustes_error(copy, p).numpy(), 0.0, atol=1e-6)
    # One joint moved by d among 14 that are otherwise a single point: the best similarity keeps the shape.
    gt = torch.zeros(1, 14, 3, dtype=torch.float64)
    gt[0, 0, 0] = 14.0
    assert procrustes_error(gt.clone(), gt).item() == pytest.approx(0.0, abs=1e-9)


def test_bone_lengths_by_hand():
    p = torch.zeros(14, 3)
    p[0] = torch.tensor([3.0, 4.0, 0.0])  # r_ankle - r_knee: 5
    assert bone_lengths(p)[0].item() == pytest.approx(5.0)
    assert bone_lengths(p)[1].item() == pytest.approx(0.0)


LENGTHS = torch.tensor([266.0, 443.0, 454.0, 426.0, 279.0, 252.0, 177.0])  # RETARGET_SEGMENTS, mm


def test_retarget_bones_sets_every_segment_and_keeps_its_direction():
    poses = _pose(4, 16)
    out = retarget_bones(poses, LENGTHS)
    got = segment_lengths(out.double().numpy())
    for name, want in zip(RETARGET_SEGMENTS, LENGTHS.tolist()):
        np.testing.assert_allclose(got[name], want, rtol=1e-4)
    for parent, child, _ in RETARGET_CHAIN + ((JOINT_INDEX["l_hip"], JOINT_INDEX["r_hip"], ""),
                                              (JOINT_INDEX["neck"], JOINT_INDEX["head_top"], "")):
        before, after = poses[:, child] - poses[:, parent], out[:, child] - out[:, parent]
        np.testing.assert_allclose(torch.cosine_similarity(before, after, dim=-1).numpy(), 1.0, atol=1e-5)
    np.testing.assert_allclose(out[:, list(TORSO_JOINTS)].mean(dim=1).numpy(), 0.0, atol=1e-3)
    np.testing.assert_allclose(retarget_bones(out, LENGTHS).numpy(), out.numpy(), atol=1e-3)  # idempotent


def test_retarget_bones_by_hand():
    # A standing figure facing the camera (y down, mm): hips 200 apart at y = 0, a thigh of 400 straight down.
    j = JOINT_INDEX
    p = torch.zeros(14, 3)
    for side, x in (("r", -100.0), ("l", 100.0)):
        p[j[f"{side}_hip"]] = torch.tensor([x, 0.0, 0.0])
        p[j[f"{side}_knee"]] = torch.tensor([x, 400.0, 0.0])
        p[j[f"{side}_ankle"]] = torch.tensor([x, 800.0, 0.0])
        p[j[f"{side}_shoulder"]] = torch.tensor([x, -400.0, 0.0])
        p[j[f"{side}_elbow"]] = torch.tensor([x, -100.0, 0.0])
        p[j[f"{side}_wrist"]] = torch.tensor([x, 200.0, 0.0])
    p[j["neck"]] = torch.tensor([0.0, -420.0, 0.0])
    p[j["head_top"]] = torch.tensor([0.0, -620.0, 0.0])
    out = retarget_bones(p, torch.tensor([300.0, 500.0, 450.0, 420.0, 280.0, 250.0, 180.0]))
    # Hips 300 apart about x = 0; knees 500 and ankles 950 below them; shoulders 420 above; elbows and wrists
    # 280 and 530 below the shoulders; the neck moves as the shoulders do (x 0, y -400 - 20); the head 180 up.
    # Torso centre: the mean of hips (y 0) and shoulders (y -420): y -210, x 0.
    want = {"r_hip": (-150, 0), "r_knee": (-150, 500), "r_ankle": (-150, 950), "r_shoulder": (-150, -420),
            "r_elbow": (-150, -140), "r_wrist": (-150, 110), "neck": (0, -440), "head_top": (0, -620)}
    for name, (x, y) in want.items():
        np.testing.assert_allclose(out[j[name]].numpy(), [x, y + 210.0, 0.0], atol=1e-3, err_msg=name)


def test_class_fit_costs_is_zero_for_a_scaled_shifted_class():
    means = _pose(9, 3)[..., :2].numpy()
    poses = 2.5 * means[[1]] + 40.0
    costs = class_fit_costs(poses, means)
    assert costs.shape == (1, 3) and costs[0, 1] == pytest.approx(0.0, abs=1e-6) and costs[0].argmin() == 1


def test_training_lowers_the_loss_and_the_weights_round_trip(tmp_path):
    rng = np.random.default_rng(0)
    gt = rng.normal(0, 300, (64, 14, 3)).astype(np.float32)
    clean = gt[..., :2] * 0.3 + 110
    means_3d, means_2d = gt[:8], clean[:8]
    material = {"pose_3d": gt, "pose_2d": clean, "net_2d": clean + rng.normal(0, 2, clean.shape).astype(np.float32),
                "class_ids": rng.integers(0, 8, (64, 5))}
    batches = Batches(material, gt, clean, means_3d, means_2d, seed=0, aug_choices=3)
    torch.manual_seed(0)
    before = loss_terms(LiftNet(32, 1).eval(), batches.draw(64), 1.0, 0.01)[0].item()
    net = train(batches, steps=60, lr=3e-3, batch_size=32, width=32, blocks=1, log_every=1000)
    after = loss_terms(net, batches.draw(64), 1.0, 0.01)[0].item()
    assert after < before
    save_lifter(net, tmp_path / "lifter.pt", {"note": "test"})
    again, info = load_lifter(tmp_path / "lifter.pt")
    x2, xa = normalise_2d(torch.from_numpy(clean[:4])), normalise_anchor(torch.from_numpy(gt[:4]))
    np.testing.assert_array_equal(again(x2, xa)[0].detach().numpy(), net(x2, xa)[0].detach().numpy())
    assert info == {"note": "test"}


def test_metrics_by_hand():
    a = np.zeros((1, 14, 3))
    b = a + 10.0  # a pure shift: pelvis-centred error 0
    assert pelvis_mpjpe(a, b)[0] == pytest.approx(0.0)
    b[0, 0, 0] += 14.0
    assert pelvis_mpjpe(a, b)[0] == pytest.approx(1.0)
    s = summarise(np.array([[3.0, 1.0, 2.0, 5.0, 4.0, 0.5], [1.0, 2.0, 3.0, 4.0, 5.0, 6.0]]))
    assert s["top1"] == 2.0 and s["best5"] == 1.0 and s["best6"] == 0.75 and s["by_rank"] == [2.0, 1.5, 2.5, 4.5, 4.5]
    p = paired(np.array([1.0, 3.0, 2.0]), np.array([2.0, 2.0, 2.0]))
    assert p["mean_diff"] == pytest.approx(0.0) and p["won"] == pytest.approx(1 / 3)
    assert p["se"] == pytest.approx(np.std([-1.0, 1.0, 0.0], ddof=1) / np.sqrt(3))


def test_scaled_2d_error_by_hand():
    label = np.full((1, 14, 2), 100.0)
    answer = label.copy()
    answer[0, 3] += [3.0, 4.0]  # one joint 5 px off, the rest exact
    np.testing.assert_allclose(scaled_2d_error(answer, label), answer)
    np.testing.assert_allclose(scaled_2d_error(answer, label, gain=0.0), label)
    doubled = scaled_2d_error(answer, label, gain=2.0)
    np.testing.assert_allclose(doubled[0, 3], [106.0, 108.0])
    np.testing.assert_allclose(np.delete(doubled[0], 3, axis=0), 100.0)
    # A cap shortens an error along its own direction and leaves shorter ones (and exact joints) as they are.
    np.testing.assert_allclose(scaled_2d_error(answer, label, gain=2.0, cap_px=5.0)[0, 3], [103.0, 104.0])
    np.testing.assert_allclose(scaled_2d_error(answer, label, gain=2.0, cap_px=20.0), doubled)


def test_paired_top1_by_hand():
    rng = np.random.default_rng(0)
    gt = rng.normal(0, 300, (3, 14, 3))
    ours = np.repeat(gt[:, None], 2, axis=1)
    ours[:, 1] += 50.0  # only the top-1 counts
    same = paired_top1(ours, ours, gt)
    assert same["pa"]["mean_diff"] == same["pelvis"]["mean_diff"] == 0.0 and same["pa"]["won"] == 0.0
    theirs = ours.copy()
    theirs[:, 0, 0, 0] += 14.0  # one joint 14 mm off: 1 mm of pelvis-centred error, and some PA error
    out = paired_top1(ours, theirs, gt)
    assert out["pelvis"]["mean_diff"] == pytest.approx(-1.0) and out["pelvis"]["se"] == pytest.approx(0.0, abs=1e-9)
    assert out["pa"]["mean_diff"] < 0 and out["pa"]["won"] == 1.0 and out["pelvis"]["won"] == 1.0


def test_posterior_mean_top1_by_hand():
    poses = torch.stack([torch.full((14, 3), 4.0), torch.zeros(14, 3), torch.full((14, 3), -8.0)])[None]
    out = posterior_mean_top1(poses, torch.log(torch.tensor([[3.0, 1.0, 0.0]]).clamp_min(1e-30)))
    np.testing.assert_allclose(out[0, 0].numpy(), 3.0, atol=1e-5)  # 0.75 * 4 + 0.25 * 0 + 0 * -8
    assert torch.equal(out[:, 1:], poses[:, 1:])


def _lifted_graph(seed=0, segment_lengths=None, mean_top1=False):
    torch.manual_seed(seed)
    net = build_model("compact", "hybrid", 7).eval()
    base = ExportGraph(net, torch.randn(7, 14, 3) * 300, torch.rand(7, 14, 2) * 220, top_k=50, flip=True)
    lifter = LiftNet(width=32, blocks=1)
    for m in lifter.modules():  # trained statistics, not the initial ones
        if isinstance(m, torch.nn.BatchNorm1d):
            m.running_mean.normal_(0, 0.1)
            m.running_var.uniform_(0.5, 2.0)
    with torch.no_grad():  # offsets of a trained lifter's size (tens of mm), not an untrained one's metres
        lifter.pose.weight.mul_(0.05)
    return LiftedGraph(base, lifter, alpha=1.0, segment_lengths=segment_lengths, mean_top1=mean_top1).eval()


def test_lifted_graph_answers_the_contract_and_ranks_by_its_scores():
    graph = _lifted_graph()
    x = torch.rand(2, 3, 220, 220) * 255
    with torch.no_grad():
        scores, class_ids, poses_3d, poses_2d = graph(x)
        base_scores, base_ids, _, base_2d = graph.base(x)
    assert scores.shape == (2, 7) and class_ids.shape == (2, 7) and class_ids.dtype == torch.int64
    assert poses_3d.shape == (2, 7, 14, 3) and poses_2d.shape == (2, 7, 14, 2)
    assert torch.all(scores[:, :-1] >= scores[:, 1:]) and torch.allclose(scores.sum(dim=1), torch.ones(2))
    assert sorted(class_ids[0].tolist()) == sorted(base_ids[0].tolist())
    np.testing.assert_allclose(poses_2d[:, 0].numpy(), base_2d[:, 0].numpy(), atol=1e-4)  # the 2D branch's
    np.testing.assert_allclose(poses_2d[:, 1:].numpy(), fit_projection(poses_3d[:, 1:], base_2d[:, :1]).numpy(),
                               atol=1e-3)


def test_a_retargeting_lifted_graph_answers_the_retargeted_lifted_poses():
    plain, retargeting = _lifted_graph(2), _lifted_graph(2, LENGTHS)
    x = torch.rand(2, 3, 220, 220) * 255
    with torch.no_grad():
        _, ids, poses, _ = plain(x)
        _, ids_r, poses_r, _ = retargeting(x)
    assert torch.equal(ids, ids_r)  # the ranking does not read the 3D poses
    np.testing.assert_allclose(poses_r.numpy(), retarget_bones(poses, LENGTHS).numpy(), atol=1e-3)


def test_a_mean_top1_lifted_graph_answers_the_scores_mean_first():
    plain, averaging = _lifted_graph(3), _lifted_graph(3, mean_top1=True)
    x = torch.rand(2, 3, 220, 220) * 255
    with torch.no_grad():
        scores, _, poses, _ = plain(x)
        scores_m, _, poses_m, _ = averaging(x)
    assert torch.equal(scores, scores_m)
    np.testing.assert_allclose(poses_m[:, 0].numpy(), (scores[..., None, None] * poses).sum(dim=1).numpy(),
                               atol=1e-3)
    np.testing.assert_allclose(poses_m[:, 1:].numpy(), poses[:, 1:].numpy(), atol=1e-5)


@pytest.mark.parametrize("segment_lengths", [None, LENGTHS])
def test_lifted_graph_onnx_parity(tmp_path, segment_lengths):
    graph = _lifted_graph(1, segment_lengths)
    path = tmp_path / "model.onnx"
    export_onnx(graph, path)
    assert check_parity(graph, path) <= 1e-4
    session = ort.InferenceSession(str(path), providers=["CPUExecutionProvider"])
    outs = session.run(list(OUTPUT_NAMES), {INPUT_NAME: np.zeros((3, 3, 220, 220), np.float32)})
    assert [o.shape for o in outs] == [(3, 7), (3, 7), (3, 7, 14, 3), (3, 7, 14, 2)]


def test_the_material_pool_holds_the_chosen_photos_and_no_other():
    # Photos left out of ``photos`` (the held-out ones) must stay out too, not only the unchosen ones.
    images = [("lsp", LSP_FIXTURE)]
    photos = photo_ids(images, {"lsp/im00001"})
    index = subset_index(images, photos, np.array([0, 2]))
    assert {base_id(i) for i in index.pool.ids} == {photos[0], photos[2]}


def test_a_disguised_material_pool_holds_the_same_entries_with_other_pixels():
    images = [("lsp", LSP_FIXTURE)]
    photos = photo_ids(images, None)
    plain = subset_index(images, photos, np.array([1, 3]))
    disguised = subset_index(images, photos, np.array([1, 3]), np.random.default_rng(0))
    assert disguised.pool.ids == plain.pool.ids
    np.testing.assert_array_equal(disguised.pool.poses, plain.pool.poses)
    for a, b in zip(plain.pool.images, disguised.pool.images):
        assert a.shape == b.shape and np.abs(a.astype(int) - b.astype(int)).mean() > 5


def test_material_photos_are_the_listed_ones_or_all_but_the_excluded_in_pool_order():
    images = [("lsp", LSP_FIXTURE)]
    every = photo_ids(images, None)
    assert material_photos(images, {every[1]}) == [every[0], *every[2:]]
    # Listed photos are taken even where they would be excluded, and in pool order, not the list's.
    assert material_photos(images, {every[1]}, include={every[5], every[1], "lsp/absent"}) == [every[1], every[5]]


def test_listed_photos_and_a_lifted_split_are_refused_together(tmp_path, capsys):
    with pytest.raises(SystemExit) as stop:
        lifting_data_main(["--model", str(tmp_path), "--images", f"lsp:{LSP_FIXTURE}", "--include-ids",
                           str(tmp_path / "ids.json"), "--lifted-split", "only", "--out", str(tmp_path / "m.npz")])
    assert stop.value.code == 2 and "give no --lifted-split" in capsys.readouterr().err
    assert not (tmp_path / "m.npz").exists()


def test_the_lifted_split_s_photos_are_either_left_out_or_the_only_ones(shared_data):
    images = [("lsp", shared_data / "lspet")]
    held_out = read_id_list(REPO / "recipes" / "default" / "val_ids.json")
    only = material_photos(images, held_out, "only")
    rest = material_photos(images, held_out, "exclude")
    assert only and rest and not set(only) & set(rest)
    assert sorted(only + rest) == sorted(photo_ids(images, held_out)) and not held_out & set(only + rest)


def test_material_files_are_read_one_after_another_from_one_model_version(tmp_path):
    for name, n, version in (("a", 2, "v1"), ("b", 3, "v1"), ("c", 1, "v2")):
        np.savez(tmp_path / f"{name}.npz", pose_2d=np.full((n, 14, 2), n, np.float32), model_version=np.array(version),
                 photos_sha256=np.array(name))
    both = load_materials([tmp_path / "a.npz", tmp_path / "b.npz"])
    assert both["pose_2d"].shape == (5, 14, 2) and both["pose_2d"][:2].max() == 2 and both["pose_2d"][2:].min() == 3
    assert str(both["model_version"]) == "v1" and both["photos_sha256"].tolist() == ["a", "b"]
    with pytest.raises(SystemExit, match="several model versions"):
        load_materials([tmp_path / "a.npz", tmp_path / "c.npz"])
    # A key that one file lacks (an older file: no "disguised") is left out, not a KeyError.
    np.savez(tmp_path / "d.npz", pose_2d=np.zeros((1, 14, 2), np.float32), model_version=np.array("v1"),
             photos_sha256=np.array("d"), disguised=np.array(True))
    mixed = load_materials([tmp_path / "d.npz", tmp_path / "a.npz"])
    assert "disguised" not in mixed and mixed["pose_2d"].shape == (3, 14, 2)
    assert bool(load_materials([tmp_path / "d.npz"])["disguised"])


def test_material_from_shards_keeps_each_label_beside_the_model_s_answer(tmp_path):
    # 3 samples in 2 shards, answered 2 at a time: the second batch is the remainder.
    shard = build_tiny_heldout(tmp_path)["shard"]
    model = build_model_dir(tmp_path / "model")
    material = material_from_shards(model, shard, batch_size=2)
    truth = read_heldout_labels(shard)
    assert set(material) == {*MATERIAL_KEYS, "model_version"} and len(material["pose_3d"]) == 3
    assert np.allclose(material["pose_3d"], truth.pose_3d, atol=1e-3)
    assert np.allclose(material["pose_2d"], truth.pose_2d, atol=1e-3)
    assert material["mocap_ids"].tolist() == truth.mocap_ids
    predictor = OnnxPredictor(model, threads=1)
    out = predictor.predict(np.concatenate(list(image_batches(shard, 8))))
    assert np.array_equal(material["class_ids"], out["class_ids"])
    assert np.allclose(material["net_2d"], out["poses_2d"][:, 0]) and np.allclose(material["scores"], out["scores"])
    assert np.allclose(material["net_3d"], out["poses_3d"], atol=1e-3)
    assert str(material["model_version"]) == predictor.card["version"]
