"""Tests of shared/sources.py: loaders, mirroring, filters, the pool and its helpers.

The in-repo fixtures (tests/fixtures/sources, see make_fixtures.py there) hold
a person facing the camera in a 64x96 image, in every supported format.
"""

from __future__ import annotations

import numpy as np
import pytest
import scipy.io

from shared.annotation_faults import annotation_faults, find_crossed_torsos
from shared.annotations import (coco_to_lsp, read_coco_annotations, read_lsp_annotations, read_lsp_joints,
                                read_mpii_annotations)
from shared.errors import DataSourceError, EmptyPoolError, InvalidInputError, ShapeError
from shared.skeleton import FLIP_PERM, JOINT_INDEX, JOINTS, NUM_JOINTS
from shared.sources import load_pool, mirror_pose, mirror_visible, pool_image, split_ids, subset_pool
from tests.support import FIXTURES

FIX = FIXTURES / "sources"
J = JOINT_INDEX

#: The fixtures' person (tests/fixtures/sources/make_fixtures.py), LSP-14 px.
POSE = np.array([
    [24, 88], [25, 72], [26, 56], [38, 56], [39, 72], [40, 88],
    [14, 56], [18, 44], [24, 32], [40, 32], [46, 44], [50, 56],
    [32, 30], [32, 12],
], np.float32)
ALL = np.ones(NUM_JOINTS, bool)


def all_but(*names: str) -> np.ndarray:
    v = ALL.copy()
    v[[J[n] for n in names]] = False
    return v


# --- mirror_pose -----------------------------------------------------------------------


def test_mirror_pose_known_answer():
    m = mirror_pose(POSE, 64)
    # x -> 63 - x, and the left joint's mirror becomes the right joint.
    np.testing.assert_allclose(m[J["r_ankle"]], (63 - 40, 88))
    np.testing.assert_allclose(m[J["l_ankle"]], (63 - 24, 88))
    np.testing.assert_allclose(m[J["r_wrist"]], (63 - 50, 56))
    np.testing.assert_allclose(m[J["head_top"]], (31, 12))
    assert m.dtype == POSE.dtype


def test_mirror_pose_twice_is_identity_batch():
    rng = np.random.default_rng(0)
    poses = rng.uniform(-50, 500, (7, 3, NUM_JOINTS, 2))
    widths = rng.integers(10, 600, (7, 3)).astype(float)
    once = mirror_pose(poses, widths)
    assert once.shape == poses.shape
    np.testing.assert_allclose(mirror_pose(once, widths), poses, atol=1e-9)
    np.testing.assert_allclose(mirror_pose(mirror_pose(poses, 321.0), 321.0), poses, atol=1e-9)
    assert not np.allclose(once, poses)


def test_mirror_visible_swaps_sides_and_is_involutive():
    v = all_but("r_ankle", "l_wrist")
    m = mirror_visible(v)
    np.testing.assert_array_equal(m, all_but("l_ankle", "r_wrist"))
    np.testing.assert_array_equal(mirror_visible(m), v)
    np.testing.assert_array_equal(FLIP_PERM[FLIP_PERM], np.arange(NUM_JOINTS))


def test_mirrored_frontal_person_is_still_uncrossed():
    # Mirroring flips x and swaps the labels: a consistent torso stays consistent.
    m = mirror_pose(POSE, 64)
    assert not find_crossed_torsos(np.stack([POSE, m]), np.stack([ALL, ALL])).any()


# --- find_crossed_torsos / annotation_faults ----------------------------------------------


def test_crossed_torso_known_answers():
    hips_swapped = POSE.copy()
    hips_swapped[[J["r_hip"], J["l_hip"]]] = hips_swapped[[J["l_hip"], J["r_hip"]]]
    shoulders_swapped = POSE.copy()
    shoulders_swapped[[J["r_shoulder"], J["l_shoulder"]]] = POSE[[J["l_shoulder"], J["r_shoulder"]]]
    every_label_swapped = POSE[FLIP_PERM]        # same picture as the person seen from behind
    profile = POSE.copy()                          # near-profile: widths +-2 px, torso 24 px
    profile[[J["r_shoulder"], J["l_shoulder"], J["r_hip"], J["l_hip"]]] = [[31, 32], [33, 32], [33, 56], [31, 56]]
    poses = np.stack([POSE, hips_swapped, shoulders_swapped, every_label_swapped, profile, hips_swapped])
    visible = np.stack([ALL] * 5 + [all_but("l_hip")])
    np.testing.assert_array_equal(find_crossed_torsos(poses, visible),
                                  [False, True, True, False, False, False])


def test_crossed_torso_margin_is_a_fraction_of_torso_length():
    # Torso length 24 px, margin 0.25 * 24 = 6 px; shoulders are 16 px wide.
    def hips(width: float) -> np.ndarray:
        p = POSE.copy()
        p[J["r_hip"]], p[J["l_hip"]] = (32 + width / 2, 56), (32 - width / 2, 56)
        return p

    poses = np.stack([hips(7.0), hips(5.0)])
    np.testing.assert_array_equal(find_crossed_torsos(poses, np.stack([ALL, ALL])), [True, False])


def test_annotation_faults_each_rule():
    nan = POSE.copy()
    nan[J["r_elbow"]] = np.nan
    nan_hidden = nan.copy()                        # NaN in an occluded joint is harmless
    crossed = POSE.copy()
    crossed[[J["r_hip"], J["l_hip"]]] = POSE[[J["l_hip"], J["r_hip"]]]
    crossed_and_nan = crossed.copy()
    crossed_and_nan[J["neck"]] = np.inf
    tiny = (POSE - POSE.mean(0)) * 0.1 + 40        # a 3.8 x 7.6 px person
    outside = POSE.copy()
    outside[J["l_wrist"]] = (63 + 5, 56)           # 5 px past the right border (tolerance 4)
    on_edge = POSE.copy()
    on_edge[J["l_wrist"]] = (63 + 3, 56)
    poses = np.stack([POSE, nan, nan_hidden, crossed, crossed_and_nan, tiny, outside, on_edge, POSE])
    visible = np.stack([ALL, ALL, all_but("r_elbow"), ALL, ALL, ALL, ALL, ALL,
                        all_but(*JOINTS[:9])])    # 5 visible joints
    sizes = np.tile([64, 96], (len(poses), 1))
    got = annotation_faults(poses, visible, sizes)
    assert list(got) == ["", "non_finite", "", "lr_swap", "non_finite", "degenerate_size",
                         "outside_image", "", "too_few_visible"]
    # Without image sizes the image rule is skipped.
    assert annotation_faults(poses, visible)[6] == ""


def test_annotation_faults_rejects_bad_shapes():
    with pytest.raises(ShapeError):
        annotation_faults(np.zeros((2, 13, 2)), np.ones((2, 13), bool))
    with pytest.raises(ShapeError):
        annotation_faults(np.zeros((2, 14, 2)), np.ones((3, 14), bool))


# --- .mat layouts ----------------------------------------------------------------------


def test_read_lsp_joints_both_layouts_and_flag_conventions():
    poses, visible, layout = read_lsp_joints(FIX / "lsp" / "joints.mat")
    assert layout == "lsp" and poses.shape == (3, NUM_JOINTS, 2) and visible.shape == (3, NUM_JOINTS)
    np.testing.assert_array_equal(visible[0], all_but("r_ankle"))    # flag 1 = occluded in LSP
    np.testing.assert_allclose(poses[0], POSE)
    poses, visible, layout = read_lsp_joints(FIX / "lspet" / "joints.mat")
    assert layout == "lspet" and poses.shape == (4, NUM_JOINTS, 2)
    np.testing.assert_array_equal(visible[0], all_but("r_ankle"))    # flag 0 = occluded in LSPET
    np.testing.assert_allclose(poses[0], POSE)


@pytest.mark.parametrize("content, words", [
    ({"joints": np.zeros((14, 2, 5))}, "shape (14, 2, 5)"),
    ({"joints": np.zeros((2000, 14, 3))}, "expected (14, 3, N)"),
    ({"points": np.zeros((14, 3, 5))}, "no 'joints'"),
    ({"joints": np.full((14, 3, 5), 2.0)}, "flags must be 0 or 1"),
])
def test_read_lsp_joints_rejects_wrong_files(tmp_path, content, words):
    scipy.io.savemat(tmp_path / "joints.mat", content)
    with pytest.raises(DataSourceError, match=words.replace("(", r"\(").replace(")", r"\)")):
        read_lsp_joints(tmp_path / "joints.mat")


def test_read_lsp_joints_rejects_a_non_mat_file(tmp_path):
    (tmp_path / "joints.mat").write_bytes(b"not matlab")
    with pytest.raises(DataSourceError):
        read_lsp_joints(tmp_path / "joints.mat")


def test_read_lsp_annotations_resolves_both_name_widths_and_counts_missing():
    lspet = read_lsp_annotations(FIX / "lspet")
    assert lspet.ids == ["lspet/im00001", "lspet/im00002", "lspet/im0004"]
    assert lspet.stats == {"annotations": 4, "images_found": 3, "images_missing": 1}
    lsp = read_lsp_annotations(FIX / "lsp")
    assert lsp.ids == ["lsp/im0001", "lsp/im0002", "lsp/im00003"]
    assert lsp.stats == {"annotations": 3, "images_found": 3, "images_missing": 0}
    assert all(p.is_file() for p in lsp.image_paths)


# --- COCO and MPII readers ----------------------------------------------------------------


def test_coco_to_lsp_known_answer_with_derived_neck_and_head():
    ann = read_coco_annotations(FIX / "coco" / "persons.json")
    assert ann.ids == ["coco/scene#11", "coco/scene#12"]
    assert ann.stats == {"annotations": 2, "skipped_crowd": 1, "images_found": 1, "images_missing": 0}
    first, second = ann.poses
    # Limb joints map straight through; the occluded (v=1) r_ankle is invisible.
    np.testing.assert_allclose(first[:12], POSE[:12])
    np.testing.assert_array_equal(ann.visible[0], all_but("r_ankle"))
    # neck = shoulder midpoint (32, 32). Eye level F = mean of eyes and ears =
    # (32, 20.5); |F - S| = 11.5, shoulders 16 px apart: rise = max(0.6 * 11.5,
    # 0.35 * 16) = 6.9 px straight up from F.
    np.testing.assert_allclose(first[J["neck"]], (32, 32))
    np.testing.assert_allclose(first[J["head_top"]], (32, 20.5 - 6.9), atol=1e-5)
    # Second person: no ears, l_eye occluded: F = (96, 20), rise = 0.6 * 12 = 7.2,
    # and the head top is invisible because an eye it uses is occluded.
    np.testing.assert_allclose(second[J["head_top"]], (96, 20 - 7.2), atol=1e-5)
    np.testing.assert_array_equal(ann.visible[1], all_but("head_top"))


def test_coco_to_lsp_falls_back_to_the_nose_and_to_invisible():
    kp = np.zeros((3, 17, 3))
    kp[:, 5] = (40, 32, 2)                 # l_shoulder
    kp[:, 6] = (24, 32, 2)                 # r_shoulder
    kp[0, 0] = (32, 24, 2)                 # nose only: rise = max(0.95 * 8, 0.5 * 16) = 8
    kp[2, 6, 2] = 0                        # no r_shoulder: neither neck nor head
    kp[2, 0] = (32, 24, 2)
    poses, visible = coco_to_lsp(kp)
    np.testing.assert_allclose(poses[0, J["head_top"]], (32, 16))
    assert visible[0, J["head_top"]] and visible[0, J["neck"]]
    assert not visible[1, J["head_top"]]   # no face point at all
    assert not visible[2, J["head_top"]] and not visible[2, J["neck"]]
    with pytest.raises(ShapeError):
        coco_to_lsp(np.zeros((17, 2)))


def test_read_mpii_annotations_finds_images_in_the_mmpose_layout():
    ann = read_mpii_annotations(FIX / "mpii" / "annotations" / "mpii_train.json")
    assert ann.ids == ["mpii/scene#0"]
    assert ann.image_paths == [FIX / "mpii" / "images" / "scene.jpg"]
    np.testing.assert_allclose(ann.poses[0][ann.visible[0]], POSE[all_but("l_ankle")])   # 1-based -> 0-based
    np.testing.assert_array_equal(ann.visible[0], all_but("l_ankle"))


def test_explicit_image_dir_is_the_only_folder(tmp_path):
    ann = read_mpii_annotations(FIX / "mpii" / "annotations" / "mpii_train.json", image_dir=tmp_path)
    assert len(ann) == 0 and ann.stats["images_missing"] == 1
    ann = read_coco_annotations(FIX / "coco" / "persons.json", image_dir=FIX / "coco")
    assert len(ann) == 2


@pytest.mark.parametrize("reader, text", [
    (read_coco_annotations, '{"images": []}'),
    (read_coco_annotations, '{"images": [], "annotations": [{"id": 1, "image_id": 3, "keypoints": [0]}]}'),
    (read_mpii_annotations, '{"not": "a list"}'),
    (read_mpii_annotations, '[{"image": "a.jpg", "joints": [[0, 0]], "joints_vis": [1]}]'),
    (read_mpii_annotations, "[{broken"),
])
def test_json_readers_reject_malformed_files(tmp_path, reader, text):
    path = tmp_path / "bad.json"
    path.write_text(text)
    with pytest.raises(DataSourceError):
        reader(path)


# --- load_pool ---------------------------------------------------------------------------


@pytest.fixture(scope="module")
def fixture_pool():
    return load_pool([("lsp", FIX / "lsp"), ("lsp", FIX / "lspet")])


def test_load_pool_counts_every_skip_and_filter(fixture_pool):
    s = fixture_pool.stats
    assert {k: v for k, v in s.items() if k.startswith("lsp/") and v} == {
        "lsp/annotations": 3, "lsp/images_found": 3, "lsp/filtered_non_finite": 1,
        "lsp/images_unreadable": 1, "lsp/kept": 1}
    assert {k: v for k, v in s.items() if k.startswith("lspet/") and v} == {
        "lspet/annotations": 4, "lspet/images_found": 3, "lspet/images_missing": 1,
        "lspet/filtered_lr_swap": 1, "lspet/filtered_outside_image": 1, "lspet/kept": 1}
    assert s["entries"] == 4 and s["images"] == 2


def test_load_pool_mirrors_entries_in_their_own_frame(fixture_pool):
    pool = fixture_pool
    assert pool.ids == ["lsp/im0001", "lspet/im00001", "lsp/im0001#m", "lspet/im00001#m"]
    np.testing.assert_array_equal(pool.image_index, [0, 1, 0, 1])
    np.testing.assert_array_equal(pool.mirrored, [False, False, True, True])
    assert pool.poses.shape == (4, NUM_JOINTS, 2) and pool.poses.dtype == np.float32
    np.testing.assert_allclose(pool.poses[0], POSE)
    np.testing.assert_allclose(pool.poses[2], mirror_pose(POSE, 64))
    np.testing.assert_array_equal(pool.visible[0], all_but("r_ankle"))
    np.testing.assert_array_equal(pool.visible[2], all_but("l_ankle"))
    assert all(im.shape == (96, 64, 3) and im.dtype == np.uint8 for im in pool.images)


def test_pool_image_is_a_view_mirrored_for_mirrored_entries(fixture_pool):
    pool = fixture_pool
    original, mirrored = pool_image(pool, 0), pool_image(pool, 2)
    assert original is pool.images[0]
    assert np.shares_memory(mirrored, pool.images[0])
    np.testing.assert_array_equal(mirrored, pool.images[0][:, ::-1])
    # The fixture image is red (BGR ~ (40, 40, 220)) on its left half.
    assert original[48, 2, 2] > 180 and mirrored[48, 2, 0] > 180


def test_load_pool_exclude_ids_before_mirroring():
    pool = load_pool([("lsp", FIX / "lsp"), ("lsp", FIX / "lspet")], exclude_ids={"lsp/im0001#m"})
    assert pool.ids == ["lspet/im00001", "lspet/im00001#m"]
    assert pool.stats["lsp/excluded"] == 1 and pool.stats["lspet/excluded"] == 0
    assert len(pool.images) == 1 and pool.image_index.tolist() == [0, 0]


def test_load_pool_without_mirroring_and_with_max_images():
    pool = load_pool([("lsp", FIX / "lsp"), ("lsp", FIX / "lspet")], mirror=False, max_images=1)
    assert pool.ids == ["lsp/im0001"] and not pool.mirrored.any()
    # im0001 is the one image decoded; the corrupt im0002 and both lspet images are capped.
    assert pool.stats["lsp/capped"] == 1 and pool.stats["lspet/capped"] == 2


def test_load_pool_json_sources():
    pool = load_pool([("coco", FIX / "coco" / "persons.json"),
                      ("mpii", FIX / "mpii" / "annotations" / "mpii_train.json")])
    assert pool.ids[:3] == ["coco/scene#11", "coco/scene#12", "mpii/scene#0"]
    assert pool.image_index.tolist() == [0, 0, 1, 0, 0, 1]
    assert pool.images[0].shape == (96, 128, 3)
    np.testing.assert_allclose(pool.poses[4], mirror_pose(pool.poses[1], 128))


def test_load_pool_errors(tmp_path):
    with pytest.raises(EmptyPoolError):
        load_pool([("lsp", FIX / "lsp"), ("lsp", FIX / "lspet")], exclude_ids={"lsp/im0001", "lspet/im00001"})
    with pytest.raises(EmptyPoolError):
        load_pool([])
    with pytest.raises(InvalidInputError, match="unknown 2D source format"):
        load_pool([("bvh", FIX / "lsp")])
    with pytest.raises(DataSourceError, match="does not exist"):
        load_pool([("lsp", tmp_path / "nowhere")])
    with pytest.raises(InvalidInputError, match="duplicate"):
        load_pool([("lsp", FIX / "lsp"), ("lsp", FIX / "lsp")])


def test_subset_pool_renumbers_images(fixture_pool):
    sub = subset_pool(fixture_pool, [3, 1])
    assert sub.ids == ["lspet/im00001#m", "lspet/im00001"]
    assert len(sub.images) == 1 and sub.image_index.tolist() == [0, 0]
    np.testing.assert_array_equal(pool_image(sub, 0), pool_image(fixture_pool, 3))
    np.testing.assert_array_equal(sub.poses[0], fixture_pool.poses[3])


def test_split_ids_is_seeded_disjoint_and_keeps_images_together():
    ids = [f"lspet/im{k:05d}" for k in range(1, 41)] + [f"coco/a{k}#{j}" for k in range(10) for j in range(3)]
    ids += [i + "#m" for i in ids]
    held, rest = split_ids(ids, 12, seed=3)
    assert (held, rest) == split_ids(list(reversed(ids)), 12, seed=3)
    assert set(held).isdisjoint(rest) and len(held) + len(rest) == 70
    assert 12 <= len(held) <= 14 and not any(i.endswith("#m") for i in held + rest)
    for k in range(10):                       # the persons of one image stay on one side
        group = {f"coco/a{k}#{j}" for j in range(3)}
        assert group <= set(held) or group <= set(rest)
    single = [f"lsp/im{k:04d}" for k in range(100)]
    assert len(split_ids(single, 25, seed=0)[0]) == 25
    with pytest.raises(InvalidInputError):
        split_ids(single, 101)


# --- the real data (../shared/data) ----------------------------------------------------------


def test_lspet_annotations(shared_data):
    ann = read_lsp_annotations(shared_data / "lspet")
    assert ann.stats == {"annotations": 10000, "images_found": 9000, "images_missing": 1000}
    assert ann.poses.shape == (9000, NUM_JOINTS, 2) and ann.visible.shape == (9000, NUM_JOINTS)
    assert ann.ids[0] == "lspet/im00001"
    joints = scipy.io.loadmat(shared_data / "lspet" / "joints.mat")["joints"]      # (14, 3, 10000)
    for i in (0, 1, 2, 500, 4321, 8999):
        k = int(ann.ids[i].removeprefix("lspet/im")) - 1                  # column of the file
        np.testing.assert_array_equal(ann.visible[i], joints[:, 2, k] == 1)
        np.testing.assert_allclose(ann.poses[i], joints[:, :2, k], rtol=1e-6)
    # im00001 as printed from the file: the right ankle is off-image and flagged 0.
    np.testing.assert_array_equal(ann.visible[0], all_but("r_ankle"))
    np.testing.assert_allclose(ann.poses[0, J["r_knee"]], (26.0309, 86.4102), atol=1e-3)


def test_lspet_pool_decodes_a_prefix(shared_data):
    pool = load_pool([("lsp", shared_data / "lspet")], max_images=40)
    assert pool.stats["lspet/images_found"] == 9000 and pool.stats["lspet/images_missing"] == 1000
    assert pool.stats["images"] <= 40 and len(pool) == 2 * pool.stats["lspet/kept"]
    assert all(im.ndim == 3 and im.shape[2] == 3 and im.dtype == np.uint8 for im in pool.images)
    n = len(pool) // 2
    widths = np.array([pool.images[k].shape[1] for k in pool.image_index[:n]])
    np.testing.assert_allclose(pool.poses[n:], mirror_pose(pool.poses[:n], widths), atol=1e-4)
    assert pool.ids[n] == pool.ids[0] + "#m"


def test_coco_samples(shared_data):
    ann = read_coco_annotations(shared_data / "samples" / "coco" / "test_coco.json")
    assert ann.stats["annotations"] == 14 and ann.stats["images_found"] == 4
    i = ann.ids.index("coco/000000000785#442619")              # all 17 keypoints visible
    assert ann.visible[i].all()
    np.testing.assert_allclose(ann.poses[i, J["r_ankle"]], (396, 341))
    np.testing.assert_allclose(ann.poses[i, J["l_wrist"]], (449, 165))
    np.testing.assert_allclose(ann.poses[i, J["neck"]], ((399 + 358) / 2, (108 + 129) / 2))
    i = ann.ids.index("coco/000000040083#198196")              # some joints unlabelled or occluded
    np.testing.assert_array_equal(ann.visible[i], all_but("r_ankle", "r_hip", "l_hip", "r_wrist", "l_elbow"))
    pool = load_pool([("coco", shared_data / "samples" / "coco" / "test_coco.json")], mirror=False)
    # The two keypoint-less annotations have too few visible joints.
    assert pool.stats["coco/filtered_too_few_visible"] == 2 and len(pool) == 12


def test_mpii_samples(shared_data):
    ann = read_mpii_annotations(shared_data / "samples" / "mpii" / "test_mpii.json")
    assert ann.stats == {"annotations": 5, "images_found": 5, "images_missing": 0}
    i = ann.ids.index("mpii/051423444#0")
    np.testing.assert_array_equal(ann.visible[i], all_but("r_ankle", "l_ankle"))
    np.testing.assert_allclose(ann.poses[i, J["head_top"]], (997.002 - 1, 181.3752 - 1), atol=1e-3)
    np.testing.assert_allclose(ann.poses[i, J["neck"]], (1026.998 - 1, 281.6248 - 1), atol=1e-3)



def test_check_excluded_catches_a_held_out_id_and_its_mirror():
    from shared.sources import check_excluded

    pool = load_pool([("lsp", FIXTURES / "sources" / "lspet")])  # mirrored: ids + "#m"
    check_excluded(pool, {"lspet/other"})
    check_excluded(pool, None)
    with pytest.raises(InvalidInputError, match="1 excluded ids"):
        check_excluded(pool, {pool.ids[0]})
    with pytest.raises(InvalidInputError):
        check_excluded(subset_pool(pool, [len(pool) - 1]), {pool.ids[0]})  # only the mirror left
