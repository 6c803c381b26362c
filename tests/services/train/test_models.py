import numpy as np
import pytest
import torch

from services.train import models
from services.train.graph import ExportGraph, decode_regression, unmirror_heatmaps, unzoom, zoom_centre, zoomed_size


@pytest.mark.parametrize("arch", models.ARCHS)
@pytest.mark.parametrize("head", models.HEADS)
def test_output_width_of_every_model(arch, head):
    net = models.build_model(arch, head, num_classes=9).eval()
    out = net(torch.rand(2, 3, 220, 220) * 255)
    assert out.shape == (2, {"classifier": 9, "regressor": 70, "hybrid": 9 + 28}[head])
    assert torch.isfinite(out).all()


def test_compact_model_size_for_cpu_serving():
    n = sum(p.numel() for p in models.build_model("compact", "classifier", 5000).parameters())
    assert 1e6 < n < 3e6


def test_compact_is_channels_last_and_computes_what_a_contiguous_copy_does():
    torch.manual_seed(0)
    net = models.build_model("compact", "hybrid", num_classes=7).eval()
    convs = [m.weight for m in net.modules() if isinstance(m, torch.nn.Conv2d)]
    assert convs and all(w.is_contiguous(memory_format=torch.channels_last) for w in convs)
    # The same weights in the default layout (PoseNet as constructed, before build_model moves it) agree.
    plain = models.PoseNet("compact", "hybrid", 7).eval()
    plain.load_state_dict(net.state_dict())
    assert all(m.weight.is_contiguous() for m in plain.modules() if isinstance(m, torch.nn.Conv2d))
    x = torch.rand(2, 3, 220, 220) * 255
    with torch.no_grad():
        assert torch.allclose(net(x), plain(x), rtol=1e-4, atol=1e-3)
    alexnet = models.build_model("alexnet", "classifier", num_classes=7)
    assert all(m.weight.is_contiguous() for m in alexnet.modules() if isinstance(m, torch.nn.Conv2d))


def grow(part, size, arch="compact", head="hybrid"):
    """(plain, grown): a network, and one with the growable ``part`` of ``size`` given the plain one's
    weights; the weights the plain one lacks are all the part's."""
    torch.manual_seed(0)
    plain = models.build_model(arch, head, 9).eval()
    grown = models.build_model(arch, head, 9, **{part: size}).eval()
    missing, unexpected = grown.load_state_dict(plain.state_dict(), strict=False)
    assert not unexpected and missing and all(k.startswith(models.GROWABLE[part]) for k in missing)
    return plain, grown


def test_a_context_path_starts_at_zero_and_then_changes_the_2d_pose():
    plain, grown = grow("context_blocks", 4)
    # 4 dilated 3x3 convolutions 64 -> 64 with batch norm, and the 1x1 output with its bias.
    assert len(list(grown.parameters())) - len(list(plain.parameters())) == 4 * 3 + 2
    n_extra = sum(p.numel() for p in grown.parameters()) - sum(p.numel() for p in plain.parameters())
    assert n_extra == 4 * (64 * 64 * 9 + 2 * 64) + 64 * 64 + 64
    convs = [m for m in grown.joints.context.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [c.dilation[0] for c in convs] == [1, 2, 4, 1, 1] and [c.padding[0] for c in convs] == [1, 2, 4, 1, 0]
    x = torch.rand(2, 3, 220, 220) * 255
    with torch.no_grad():
        torch.testing.assert_close(grown(x), plain(x), rtol=0, atol=0)
        torch.nn.init.normal_(convs[-1].weight, std=1.0)
        moved = grown(x) - plain(x)
    # The logits stay; the 2D pose moves (a little: untrained heatmaps are nearly flat).
    assert moved[:, :9].abs().max() == 0 and moved[:, 9:].abs().max() > 1e-3


@pytest.mark.parametrize("arch", ["compact", "alexnet"])
def test_the_global_context_starts_at_zero_and_adds_a_linear_map_of_the_embedding_at_every_cell(arch):
    plain, grown = grow("global_context", 1, arch)
    width = plain.output.in_features  # the embedding the logits come from: 256 (compact), 4096 (alexnet)
    n_extra = sum(p.numel() for p in grown.parameters()) - sum(p.numel() for p in plain.parameters())
    assert n_extra == width * models.JOINT_BRANCH_WIDTH + models.JOINT_BRANCH_WIDTH
    x = torch.rand(2, 3, 220, 220) * 255
    with torch.no_grad():
        torch.testing.assert_close(grown(x), plain(x), rtol=0, atol=0)
        # Known answer: a bias alone (weights still zero) is the same for every image and cell, so it
        # equals the plain branch with that bias added to its mixing input, i.e. to the first lateral's bias.
        torch.nn.init.normal_(grown.joints.embedding.bias, std=1.0)
        plain.joints.laterals[0].bias += grown.joints.embedding.bias
        torch.testing.assert_close(grown(x), plain(x), rtol=1e-5, atol=1e-4)
        torch.nn.init.normal_(grown.joints.embedding.weight, std=1.0)
        moved = grown(x) - plain(x)
    # The logits stay; the 2D pose now depends on the embedding.
    assert moved[:, :9].abs().max() == 0 and moved[:, 9:].abs().max() > 1e-3


def test_a_refinement_stage_starts_at_zero_and_then_moves_the_2d_pose_from_the_first_stage_scores():
    plain, grown = grow("refine_blocks", 3)
    # A 1x1 convolution (64 + 14 -> 64, no bias) with batch norm, 3 dilated 3x3 convolutions 64 -> 64 with
    # batch norm, and the 1x1 output 64 -> 14 with its bias.
    w, j = models.JOINT_BRANCH_WIDTH, 14
    n_extra = sum(p.numel() for p in grown.parameters()) - sum(p.numel() for p in plain.parameters())
    assert n_extra == (w + j) * w + 2 * w + 3 * (w * w * 9 + 2 * w) + w * j + j
    convs = [m for m in grown.joints.refine.modules() if isinstance(m, torch.nn.Conv2d)]
    assert [c.dilation[0] for c in convs] == [1, 2, 4, 8, 1] and [c.padding[0] for c in convs] == [0, 2, 4, 8, 0]
    x = torch.rand(2, 3, 220, 220) * 255
    with torch.no_grad():
        torch.testing.assert_close(grown(x), plain(x), rtol=0, atol=0)
        _, first = plain(x, heatmaps=True)
        # Known answer: with the output's weights still zero, its bias alone is added to every cell of
        # each joint's first-stage scores.
        torch.nn.init.normal_(convs[-1].bias, std=1.0)
        _, refined = grown(x, heatmaps=True)
        torch.testing.assert_close(refined, first + convs[-1].bias[None, :, None, None], rtol=1e-5, atol=1e-5)
        torch.nn.init.normal_(convs[-1].weight, std=1.0)
        moved = grown(x) - plain(x)
    # The logits stay; the 2D pose moves.
    assert moved[:, :9].abs().max() == 0 and moved[:, 9:].abs().max() > 1e-3


@pytest.mark.parametrize("arch,head", [("compact", "hybrid"), ("compact", "regressor"), ("alexnet", "classifier")])
def test_backbone_blocks_start_as_the_identity_and_then_change_every_output(arch, head):
    plain, grown = grow("backbone_blocks", 2, arch, head)
    # Two blocks after each tapped layer, each two 3x3 convolutions C -> C (no bias) with batch norm.
    channels = [c for _, c in models.TAPS[arch]]
    n_extra = sum(p.numel() for p in grown.parameters()) - sum(p.numel() for p in plain.parameters())
    assert n_extra == sum(2 * 2 * (c * c * 9 + 2 * c) for c in channels)
    assert sorted(grown.blocks) == sorted(str(i) for i, _ in models.TAPS[arch])
    x = torch.rand(2, 3, 220, 220) * 255
    with torch.no_grad():
        torch.testing.assert_close(grown(x), plain(x), rtol=0, atol=0)
        for block in grown.blocks.values():
            for residual in block:
                torch.nn.init.normal_(residual.body[-1].weight, std=1.0)
        moved = (grown(x) - plain(x)).abs()
    assert (moved.amax(dim=0) > 0).all()  # every output (logits, 2D pose) now depends on them


def test_backbone_blocks_appended_after_trained_ones_start_as_the_identity():
    torch.manual_seed(0)
    one = models.build_model("compact", "hybrid", 9, backbone_blocks=1).eval()
    for block in one.blocks.values():  # as if trained: block 0 no longer the identity
        torch.nn.init.normal_(block[0].body[-1].weight, std=1.0)
    three = models.build_model("compact", "hybrid", 9, backbone_blocks=3).eval()
    missing, unexpected = three.load_state_dict(one.state_dict(), strict=False)
    assert not unexpected and {k.split(".")[2] for k in missing} == {"1", "2"}
    x = torch.rand(2, 3, 220, 220) * 255
    with torch.no_grad():
        torch.testing.assert_close(three(x), one(x), rtol=0, atol=0)


def test_normalisation_is_inside_the_net():
    net = models.build_model("compact", "classifier", 3)
    x = torch.tensor(models.IMAGE_MEAN).view(1, 3, 1, 1).expand(1, 3, 4, 4)
    assert torch.allclose(net.normalise(x), torch.zeros(1, 3, 4, 4), atol=1e-6)


def test_regression_encoding_known_values_and_round_trip():
    pose_3d = torch.zeros(1, 14, 3)
    pose_3d[0, 0] = torch.tensor([1200.0, -600.0, 0.0])
    pose_2d = torch.zeros(1, 14, 2)
    pose_2d[0, 1] = torch.tensor([220.0, 110.0])
    enc = models.encode_regression_targets(pose_3d, pose_2d)
    assert enc.shape == (1, 70)
    assert enc[0, :3].tolist() == pytest.approx([1.0, -0.5, 0.0])
    assert enc[0, 42:44].tolist() == pytest.approx([-1.0, -1.0])  # u = v = 0
    assert enc[0, 44:46].tolist() == pytest.approx([1.0, 0.0])
    back_3d, back_2d = decode_regression(enc)
    torch.testing.assert_close(back_3d, pose_3d)
    torch.testing.assert_close(back_2d, pose_2d)


def test_unknown_architecture_or_head_is_refused():
    with pytest.raises(ValueError, match="architecture"):
        models.build_model("resnet", "classifier", 3)
    with pytest.raises(ValueError, match="head"):
        models.build_model("compact", "ranker", 3)
    with pytest.raises(ValueError, match="hybrid"):
        models.build_model("compact", "classifier", 3, context_blocks=1)
    with pytest.raises(ValueError, match="hybrid"):
        models.build_model("compact", "regressor", 3, global_context=1)
    with pytest.raises(ValueError, match="hybrid"):
        models.build_model("compact", "classifier", 3, refine_blocks=1)


def test_export_graph_sorts_scores_and_gathers_class_means():
    net = models.build_model("compact", "classifier", 6).eval()
    means_3d = torch.arange(6.0).view(6, 1, 1).expand(6, 14, 3)
    means_2d = torch.arange(6.0).view(6, 1, 1).expand(6, 14, 2) * 10
    graph = ExportGraph(net, means_3d, means_2d, top_k=50).eval()
    assert graph.top_k == 6  # min(top_k, K)
    scores, ids, p3, p2 = graph(torch.rand(3, 3, 220, 220) * 255)
    assert (scores[:, :-1] >= scores[:, 1:]).all() and torch.allclose(scores.sum(1), torch.ones(3))
    assert ids.dtype == torch.int64 and p3.shape == (3, 6, 14, 3) and p2.shape == (3, 6, 14, 2)
    torch.testing.assert_close(p3[:, :, 0, 0], ids.float())
    torch.testing.assert_close(p2[:, :, 5, 1], ids.float() * 10)


def test_soft_argmax_of_a_peak_is_its_cell_centre_and_of_a_flat_map_the_middle():
    logits = torch.zeros(1, 2, 4, 5)
    logits[0, 0, 1, 3] = 100.0  # row 1, column 3 of a 4 x 5 grid over 220 px
    uv = models.soft_argmax(logits)
    assert uv.shape == (1, 2, 2)
    assert uv[0, 0].tolist() == pytest.approx([3.5 * 220 / 5, 1.5 * 220 / 4])
    assert uv[0, 1].tolist() == pytest.approx([110.0, 110.0])  # uniform: the mean of the centres


def test_hybrid_output_splits_into_logits_and_a_2d_pose_inside_the_box():
    net = models.build_model("compact", "hybrid", 9).eval()
    logits, pose_2d = models.split_hybrid(net(torch.rand(2, 3, 220, 220) * 255))
    assert logits.shape == (2, 9) and pose_2d.shape == (2, 14, 2)
    assert ((pose_2d > 0) & (pose_2d < 220)).all()  # an expectation over cell centres


def _hybrid_graph(refine, k=6):
    torch.manual_seed(0)
    net = models.build_model("compact", "hybrid", k).eval()
    means_3d = torch.randn(k, 14, 3) * 300
    means_2d = means_3d[..., :2] * 0.1 + 110 + torch.randn(k, 14, 2)
    return net, means_3d, means_2d, ExportGraph(net, means_3d, means_2d, top_k=4, refine=refine).eval()


def test_hybrid_graph_places_every_class_mean_on_the_branch_2d_pose():
    from shared.camera import place_on_image, weak_perspective_fit

    net, means_3d, means_2d, graph = _hybrid_graph(refine=True)
    x = torch.rand(3, 3, 220, 220) * 255
    with torch.no_grad():
        scores, ids, p3, p2 = graph(x)
        _, branch = models.split_hybrid(net(x))
    assert p3.shape == (3, 4, 14, 3) and p2.shape == (3, 4, 14, 2)
    torch.testing.assert_close(p2, branch.unsqueeze(1).expand(-1, 4, -1, -1))  # one 2D answer, T times
    # Against the numpy reference, hypothesis by hypothesis.
    scale, offset = weak_perspective_fit(means_3d.numpy(), means_2d.numpy())
    c = ids.numpy()
    want = place_on_image(means_3d.numpy()[c], p2.numpy(), scale[c], offset[c])
    np.testing.assert_allclose(p3.numpy(), want, rtol=1e-4, atol=1e-2)
    np.testing.assert_allclose(p3[..., 2].numpy(), want[..., 2], atol=1e-3)  # depths: the class means
    assert (scores[:, :-1] >= scores[:, 1:]).all()


def test_hybrid_graph_without_refinement_serves_the_class_means():
    _, means_3d, means_2d, graph = _hybrid_graph(refine=False)
    with torch.no_grad():
        _, ids, p3, p2 = graph(torch.rand(2, 3, 220, 220) * 255)
    torch.testing.assert_close(p3, means_3d[ids])
    torch.testing.assert_close(p2, means_2d[ids])


@pytest.mark.parametrize("refine", [True, False])
def test_the_flip_graph_runs_on_the_device_of_its_net(refine):
    # Every tensor of the answer stage lives on the graph's device: the "meta" device (shapes only)
    # stands in for a GPU, and any CPU-built constant would fail to mix with it.
    net = models.build_model("compact", "hybrid", 6).eval()
    graph = ExportGraph(net, torch.randn(6, 14, 3) * 300, torch.rand(6, 14, 2) * 220, top_k=3,
                               refine=refine, flip=True).eval().to("meta")
    with torch.no_grad():
        shapes = [tuple(o.shape) for o in graph(torch.empty(2, 3, 220, 220, device="meta"))]
    assert shapes == [(2, 3), (2, 3), (2, 3, 14, 3), (2, 3, 14, 2)]


def test_unmirror_heatmaps_puts_a_mirrored_peak_back_on_the_image_joint():
    # A peak of the right ankle (joint 0) in the mirrored image's column c is the left ankle's
    # (joint 5) in the image's column w - 1 - c; the rows stay.
    h = torch.full((1, 14, 3, 4), -50.0)
    h[0, 0, 2, 0] = 50.0
    back = unmirror_heatmaps(h)
    assert back[0, 5, 2, 3] == 50.0 and back[0, 5].sum() == 50.0 - 11 * 50.0
    torch.testing.assert_close(unmirror_heatmaps(back), h)  # an involution


def test_the_flip_averages_the_heatmap_scores_so_a_sure_pass_outvotes_a_hesitating_one():
    # A net whose branch is sure of a joint in the image and hesitates between that place and another
    # in its mirror. Averaging the two answers would land between the places; averaging the scores
    # (the geometric mean of the two distributions) keeps the place both give weight to. Worked by hand
    # on a 1 x 4 grid of 55 px cells (centres 27.5, 82.5, 137.5, 192.5 px).
    net = models.build_model("compact", "hybrid", 2).eval()
    image_scores = torch.tensor([[-9.0, 5.0, -9.0, -9.0]])   # cell 1
    mirror_scores = torch.tensor([[0.0, -9.0, 0.5, -9.0]])   # in the mirror's frame; back: cells 1 and 3

    def forward(image, heatmaps=True):  # per image of the batch: the plain pass and the mirrored one share it
        h = torch.full((len(image), 14, 1, 4), -30.0)
        for b in range(len(image)):
            mirrored = bool(image[b, 0, 0, 0] == 1.0)
            h[b, 3 if mirrored else 2] = mirror_scores if mirrored else image_scores  # l_hip 3 -> r_hip 2
        return torch.zeros(len(image), 2), h

    net.forward = forward
    graph = ExportGraph(net, torch.zeros(2, 14, 3), torch.zeros(2, 14, 2), top_k=1, flip=True)
    image = torch.zeros(1, 3, 220, 220)
    image[0, 0, 0, -1] = 1.0  # the mirrored image has its marker at [0, 0]
    with torch.no_grad():
        u = float(graph(image)[3][0, 0, 2, 0])
    # The mean of [-9, 5, -9, -9] and the mirror's scores reversed, [-9, 0.5, -9, 0]; then the half px
    # between the cell grid's mirror and the pixel grid's (FLIP_SHIFT_PX).
    p = torch.softmax(torch.tensor([-9.0, 2.75, -9.0, -4.5]), 0)
    assert u == pytest.approx(float((p * torch.tensor([27.5, 82.5, 137.5, 192.5])).sum()) - 0.5, abs=1e-3)
    assert abs(u - 82.0) < 0.1  # the answers' mean would be about 103 px


@pytest.mark.parametrize(("head", "zoom"), [("classifier", 1.0), ("hybrid", 1.0), ("hybrid", 1.1)])
def test_the_flip_pass_batched_with_the_plain_one_answers_as_two_passes(head, zoom):
    # forward runs the net once on [image, mirror]; answer (the training validation's path) runs it twice.
    torch.manual_seed(2)
    extra = {"context_blocks": 1, "refine_blocks": 1} if head == "hybrid" else {}
    net = models.build_model("compact", head, 6, **extra).eval()
    graph = ExportGraph(net, torch.randn(6, 14, 3) * 300, torch.rand(6, 14, 2) * 220, top_k=4,
                               flip=True, zoom=zoom).eval()
    x = torch.rand(3, 3, 220, 220) * 255
    with torch.no_grad():
        batched = graph(x)
        seen = graph.seen(x)
        two_passes = graph.answer(*net(seen, heatmaps=True), seen)
    assert batched[0].shape == (3, 4) and batched[3].shape == (3, 4, 14, 2)
    for got, want in zip(batched, two_passes):
        torch.testing.assert_close(got, want, rtol=1e-4, atol=1e-3)


@pytest.mark.parametrize("head", ["classifier", "hybrid"])
def test_test_time_flip_answers_an_image_and_its_mirror_alike(head):
    # With the flip, the answer to the mirrored image is the mirror of the answer to the image.
    from shared.clustering import mirror_classes
    from shared.skeleton import FLIP_PERM

    torch.manual_seed(1)
    net = models.build_model("compact", head, 6).eval()
    base = torch.randn(3, 14, 3) * 300
    mirrored = base.clone()
    mirrored[..., 0] *= -1
    means_3d = torch.cat([base, mirrored[:, FLIP_PERM]])  # classes 0-2 and their mirrors 3-5
    assert mirror_classes(means_3d.numpy()).tolist() == [3, 4, 5, 0, 1, 2]
    graph = ExportGraph(net, means_3d, torch.rand(6, 14, 2) * 220, top_k=6, flip=True).eval()
    x = torch.rand(1, 3, 220, 220) * 255
    with torch.no_grad():
        scores, ids, _, p2 = graph(x)
        scores_m, ids_m, _, p2_m = graph(torch.flip(x, dims=[3]))
    torch.testing.assert_close(scores_m, scores)
    assert ((ids_m - ids).abs() == 3).all()  # each class answered by its mirror
    if head == "hybrid":
        torch.testing.assert_close(p2_m[0, 0, FLIP_PERM] * torch.tensor([-1.0, 1.0]) + torch.tensor([219.0, 0.0]),
                                   p2[0, 0], rtol=1e-5, atol=1e-3)
    with pytest.raises(ValueError, match="class head"):
        ExportGraph(models.build_model("compact", "regressor", 6), flip=True)


def test_zoomed_size_rounds_to_a_centred_side_and_refuses_a_zoom_out():
    assert [zoomed_size(z) for z in (1.0, 1.1, 1.15, 1.2)] == [220, 242, 252, 264]
    with pytest.raises(ValueError, match="zoom >= 1"):
        zoomed_size(0.9)


def test_zoom_centre_is_the_zoom_affine_warp():
    # Brute-force reference: OpenCV's bilinear warp by shared.camera.zoom_affine about the centre pixel.
    import cv2

    from shared.camera import zoom_affine

    image = np.random.default_rng(0).uniform(0, 255, (220, 220, 3)).astype(np.float32)
    want = cv2.warpAffine(image, zoom_affine(220, 220, 242 / 220), (220, 220), flags=cv2.INTER_LINEAR)
    got = zoom_centre(torch.from_numpy(image.transpose(2, 0, 1)[None].copy()), 242)[0].numpy()
    assert np.abs(got.transpose(1, 2, 0) - want).max() < 0.05  # OpenCV's weights are fixed point


def test_unzoom_known_answers():
    # Zoomed 1.1 about the centre pixel 109.5: the centre stays, the zoomed frame's 0 is 109.5 - 109.5 / 1.1.
    points = torch.tensor([[109.5, 109.5], [0.0, 219.0]])
    got = unzoom(points, 1.1)
    torch.testing.assert_close(got, torch.tensor([[109.5, 109.5], [109.5 / 11, 219.0 - 109.5 / 11]]))
    assert unzoom(points, 1.0) is points


def test_a_zoomed_graph_answers_where_the_joint_is_in_the_crop():
    # A net whose every joint's heatmap is the image's brightness (one cell a px): its soft-argmax is the
    # brightness's centroid, plus the half px from the pixel grid to the cell grid. A blob centred at
    # (50, 80) lands about 6 px further from the centre once zoomed 1.1; mapped back it is where it was.
    net = models.build_model("compact", "hybrid", 2).eval()

    def forward(image, heatmaps=True):
        return torch.zeros(len(image), 2), torch.log(image[:, :1] + 1e-12).expand(-1, 14, -1, -1)

    net.forward = forward
    yy, xx = np.mgrid[0:220, 0:220]
    blob = torch.from_numpy(np.exp(-((xx - 50.0) ** 2 + (yy - 80.0) ** 2) / 18.0)).float()
    image = blob.expand(1, 3, 220, 220).contiguous()
    means = torch.zeros(2, 14, 3), torch.zeros(2, 14, 2)
    plain = ExportGraph(net, *means, top_k=1)
    zoomed = ExportGraph(net, *means, top_k=1, zoom=1.1)
    with torch.no_grad():
        at, seen = plain(image)[3][0, 0, 0], plain(zoom_centre(image, 242))[3][0, 0, 0]
        back = zoomed(image)[3][0, 0, 0]
    torch.testing.assert_close(at, torch.tensor([50.5, 80.5]), rtol=0, atol=1e-2)
    torch.testing.assert_close(seen, torch.tensor([109.5 - 59.5 * 1.1, 109.5 - 29.5 * 1.1]) + 0.5, rtol=0, atol=2e-2)
    torch.testing.assert_close(back, torch.tensor([50.0, 80.0]) + 0.5 / 1.1, rtol=0, atol=2e-2)
    assert plain.seen(image) is image  # no zoom: the crop itself
    assert torch.equal(zoomed.seen(image), zoom_centre(image, 242))


def test_soft_argmax_answers_float32_px_for_bfloat16_scores():
    # In bfloat16 the px near 220 step by 1; the expectation is taken in float32.
    logits = torch.zeros(1, 1, 4, 5, dtype=torch.bfloat16)
    logits[0, 0, 3, 4] = 100.0
    uv = models.soft_argmax(logits)
    assert uv.dtype == torch.float32
    assert uv[0, 0].tolist() == pytest.approx([4.5 * 220 / 5, 3.5 * 220 / 4])
