"""Tests of shared/mocap.py: BVH parsing and forward kinematics, the rig tables,
the H3.6M loader, alignment, and the 5 cm pose selection.

Known answers are computed by hand in the comments; real-data tests use small
subsets of ../shared/data and skip when it is absent.
"""

from __future__ import annotations

import numpy as np
import pytest

from shared import mocap
from shared.bvh import BVH_TO_WORLD, forward_kinematics, is_tpose, joint_rotations, read_bvh
from shared.distinct import align_poses, select_distinct_poses
from shared.errors import DataSourceError, InvalidInputError, ShapeError, UnknownJointError
from shared.skeleton import JOINT_INDEX, torso_centre
from tests.support import FIXTURES

FIX = FIXTURES / "mocap"
CMU_MM = 25.4 / 0.45  # one ASF unit
J = JOINT_INDEX


def bone_lengths(poses: np.ndarray, a: str, b: str) -> np.ndarray:
    return np.linalg.norm(poses[:, J[a]] - poses[:, J[b]], axis=-1)


def max_joint_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Largest per-joint Euclidean distance between (..., 14, 3) poses."""
    return np.linalg.norm(a - b, axis=-1).max(axis=-1)


# --- BVH parsing and forward kinematics ---------------------------------------------

def test_forward_kinematics_of_two_bones_matches_hand_computation():
    bvh = read_bvh(FIX / "two_bone_zxy.bvh")
    assert bvh.skeleton.names == ["Base", "Elbow", "Elbow/end"]
    assert bvh.motion.shape == (2, 9) and bvh.frame_time_s == 0.5
    positions, rotations = forward_kinematics(bvh)
    # Frame 0: root at (1,2,3), Rz(90) takes x to y, so Elbow = (1,2,3) + (0,10,0);
    # the elbow's Rx(90) takes its (0,5,0) End Site to (0,0,5), which Rz(90) keeps.
    # Frame 1: root Rz(90) @ Rx(90) (order ZXY) maps x->y, y->z: Elbow = (0,10,0),
    # End Site = Elbow + (0,0,5).
    expected = np.array([
        [[1, 2, 3], [1, 12, 3], [1, 12, 8]],
        [[0, 0, 0], [0, 10, 0], [0, 10, 5]],
    ], dtype=float)
    np.testing.assert_allclose(positions, expected, atol=1e-9)
    cyclic = np.array([[0, 0, 1], [1, 0, 0], [0, 1, 0]], dtype=float)
    np.testing.assert_allclose(rotations[1, 0], cyclic, atol=1e-12)


def test_same_motion_in_another_channel_order_gives_same_positions():
    # The second file lists the root's channels interleaved (Zposition Xrotation
    # Xposition Yrotation Yposition Zrotation) and writes frame 1's root rotation
    # as Rx(90) @ Ry(90), which equals Rz(90) @ Rx(90). Its elbow has OFFSET
    # (4,0,0) plus an Xposition channel of 6: the same (10,0,0) translation.
    a, _ = forward_kinematics(read_bvh(FIX / "two_bone_zxy.bvh"))
    b_bvh = read_bvh(FIX / "two_bone_interleaved.bvh")
    b, _ = forward_kinematics(b_bvh)
    assert b_bvh.skeleton.names[0] == "pelvis_root"
    np.testing.assert_allclose(b, a, atol=1e-9)
    np.testing.assert_allclose(b[1, 2], [0, 10, 5], atol=1e-9)


def test_joint_rotations_compose_in_listed_order():
    # Listed "Zrotation Xrotation Yrotation": R = Rz @ Rx @ Ry (intrinsic).
    rz90 = np.array([[0, -1, 0], [1, 0, 0], [0, 0, 1]], dtype=float)
    rx90 = np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]], dtype=float)
    r = joint_rotations(("Zrotation", "Xrotation", "Yrotation"), np.array([[90.0, 90.0, 0.0]]))
    np.testing.assert_allclose(r[0], rz90 @ rx90, atol=1e-12)
    r = joint_rotations(("Xrotation", "Zrotation"), np.array([[90.0, 90.0]]))
    np.testing.assert_allclose(r[0], rx90 @ rz90, atol=1e-12)
    assert joint_rotations(("Xposition",), np.zeros((1, 1))) is None


def test_forward_kinematics_computes_only_the_requested_chain():
    bvh = read_bvh(FIX / "cmu_minimal.bvh")
    wrist = bvh.skeleton.index("LeftWrist")
    positions, _ = forward_kinematics(bvh, [wrist])
    full, _ = forward_kinematics(bvh)
    np.testing.assert_array_equal(positions[:, wrist], full[:, wrist])
    assert np.isnan(positions[:, bvh.skeleton.index("RightAnkle")]).all()


def test_bvh_to_world_is_a_proper_rotation_taking_y_up_to_z_up():
    r = BVH_TO_WORLD
    np.testing.assert_allclose(r @ r.T, np.eye(3))
    assert np.linalg.det(r) == pytest.approx(1.0)
    np.testing.assert_array_equal(r @ [1, 2, 3], [1, -3, 2])


def test_load_bvh_maps_cmu_rig_to_lsp_in_world_mm_and_drops_added_tpose():
    clip = mocap.load_bvh(FIX / "cmu_minimal.bvh")
    assert clip.rig == "cmu" and clip.id == "mocap/cmu_minimal"
    assert clip.fps == pytest.approx(120.0, rel=1e-4)
    # Frame 0 (all channels zero: arms straight out) is an added T-pose, frame 1 is not.
    np.testing.assert_array_equal(clip.frames, [1, 2])
    assert clip.poses.shape == (2, 14, 3)
    # Frame 1 in BVH units: root at (10,20,30); the shoulders turn the arms down.
    # r_ankle = root + (-1,-1,0) + 2*(0,-7,0) = (9,5,30); r_wrist = root + chest
    # (0,4,0) + (-3,0,0) + Rz(90)@(-9,0,0) = (7,15,30); head_top = root +
    # (0,4+1+1+2,0) = (10,28,30). World = (x, -z, y) * 56.444 mm.
    bvh_units = {"r_ankle": (9, 5, 30), "r_wrist": (7, 15, 30), "l_elbow": (13, 19, 30),
                 "neck": (10, 25, 30), "head_top": (10, 28, 30)}
    for name, (x, y, z) in bvh_units.items():
        np.testing.assert_allclose(clip.poses[0, J[name]], np.array([x, -z, y]) * CMU_MM, atol=1e-9)


def test_load_bvh_keeps_tpose_when_asked_and_honours_mm_per_unit():
    clip = mocap.load_bvh(FIX / "cmu_minimal.bvh", drop_added_tpose=False, mm_per_unit=10.0,
                          sequence_id="x/y")
    np.testing.assert_array_equal(clip.frames, [0, 1, 2])
    assert clip.id == "x/y"
    np.testing.assert_array_equal(is_tpose(clip.poses), [True, False, False])
    np.testing.assert_allclose(clip.poses[1, J["r_ankle"]], [90, -300, 50], atol=1e-9)
    with pytest.raises(InvalidInputError):
        mocap.load_bvh(FIX / "cmu_minimal.bvh", mm_per_unit=0.0)


def test_bvh_of_unknown_joints_raises_naming_the_missing_joints():
    with pytest.raises(UnknownJointError) as err:
        mocap.load_bvh(FIX / "two_bone_zxy.bvh")
    missing = err.value.fields["missing"]
    assert set(missing) == {"cmu", "cc_base"}
    assert "RightAnkle" in missing["cmu"] and "Head" not in missing["cmu"]
    # The rig's derived head top is reported through the joint it hangs from.
    assert "CC_Base_Head" in missing["cc_base"]
    assert "RightAnkle" in str(err.value)


@pytest.mark.parametrize("edit, reason", [
    (lambda t: t.replace("Frames: 2", "Frames: 3"), "values"),
    (lambda t: t.replace("Zrotation Xrotation Yrotation", "Zrotation Xrotation Wrotation"), "unknown channel"),
    (lambda t: t.replace("MOTION", "MOTIONS"), "MOTION"),
    (lambda t: t.replace("OFFSET 10 0 0", "OFFSET 10 0"), "malformed"),
    (lambda t: t.replace("0.5\n1 2 3", "0.5\n1 x 3"), "not numbers"),
])
def test_malformed_bvh_raises_data_source_error(tmp_path, edit, reason):
    path = tmp_path / "bad.bvh"
    path.write_text(edit((FIX / "two_bone_zxy.bvh").read_text()))
    with pytest.raises(DataSourceError, match=reason):
        read_bvh(path)


def test_missing_paths_raise_data_source_error(tmp_path):
    with pytest.raises(DataSourceError):
        mocap.load_bvh(tmp_path / "absent.bvh")
    with pytest.raises(DataSourceError):
        mocap.load_h36m(tmp_path / "absent.npz")
    with pytest.raises(DataSourceError, match="no such"):
        mocap.build_library([("bvh", tmp_path / "absent")])
    with pytest.raises(DataSourceError, match="no .bvh"):
        mocap.build_library([("bvh", tmp_path)])
    with pytest.raises(DataSourceError, match="format"):
        mocap.build_library([("c3d", FIX)])


# --- The real rigs -------------------------------------------------------------------

@pytest.mark.parametrize("rel, root, rig", [
    ("walk/02_01.bvh", "Hips", "cmu"),
    ("iclone/002/002_01.bvh", "RL_BoneRoot", "cc_base"),
    ("iclone/007/007_03.bvh", "CC_Base_Hip", "cc_base"),
])
def test_real_rigs_load_with_constant_human_sized_bones(shared_data, rel, root, rig):
    path = shared_data / "cmu" / rel
    assert read_bvh(path).skeleton.names[0] == root
    clip = mocap.load_bvh(path)
    assert clip.rig == rig and np.isfinite(clip.poses).all()
    for a, b, lo, hi in [("l_hip", "l_knee", 350, 550), ("r_hip", "r_knee", 350, 550),
                         ("l_knee", "l_ankle", 330, 550), ("r_shoulder", "r_elbow", 220, 380),
                         ("l_elbow", "l_wrist", 150, 330)]:
        length = bone_lengths(clip.poses, a, b)
        assert length.std() < 1.0, (a, b)
        assert lo < length.mean() < hi, (a, b, length.mean())
    # Neck to head top spans the neck's joints, so it bends, but stays head-sized.
    assert 130 < np.median(bone_lengths(clip.poses, "neck", "head_top")) < 260
    # z is up: the head top is above the ankles, by a person's height, in most frames.
    height = clip.poses[:, J["head_top"], 2] - clip.poses[:, [J["l_ankle"], J["r_ankle"]], 2].min(axis=1)
    assert 1300 < np.median(height) < 1900


def test_iclone_added_tpose_is_dropped_and_real_first_frames_kept(shared_data):
    path = shared_data / "cmu" / "iclone" / "007" / "007_03.bvh"
    raw = read_bvh(path)
    clip = mocap.load_bvh(path)
    assert clip.frames[0] == 1 and len(clip.frames) == raw.motion.shape[0] - 1
    kept_all = mocap.load_bvh(path, drop_added_tpose=False)
    assert is_tpose(kept_all.poses[:1])[0]
    np.testing.assert_array_equal(kept_all.poses[1:], clip.poses)
    # This clip's frame 0 is already motion (continuous with frame 1), not a T-pose.
    other = mocap.load_bvh(shared_data / "cmu" / "iclone" / "001" / "001_01.bvh")
    assert other.frames[0] == 0


def test_cc_base_head_top_is_12_cm_along_the_head_axis(shared_data):
    path = shared_data / "cmu" / "iclone" / "007" / "007_03.bvh"
    clip = mocap.load_bvh(path, drop_added_tpose=False)
    bvh = read_bvh(path)
    positions, _ = forward_kinematics(bvh, [bvh.skeleton.index("CC_Base_Head")])
    head = positions[:, bvh.skeleton.index("CC_Base_Head")] * 10.0 @ BVH_TO_WORLD.T
    np.testing.assert_allclose(np.linalg.norm(clip.poses[:, J["head_top"]] - head, axis=-1), 120.0, atol=1e-6)
    # In the upright calibration T-pose the head axis is vertical: straight up.
    np.testing.assert_allclose(clip.poses[0, J["head_top"]] - head[0], [0, 0, 120], atol=2.0)


def test_bvh_folder_source_is_sorted_and_ids_are_relative(shared_data):
    ids = [c.id for c in mocap.iter_source("bvh", shared_data / "cmu" / "walk")]
    assert ids == sorted(ids) and ids[0] == "walk/02_01" and len(ids) == 16


# --- Human3.6M -----------------------------------------------------------------------

def test_load_h36m_gives_lsp_joints_by_the_readme_mapping(shared_data):
    path = shared_data / "h36m" / "S1.npz"
    clips = mocap.load_h36m(path)
    raw = np.load(path)
    keys = sorted(k for k in raw.files if k not in ("joint_names", "parents", "fps"))
    assert [c.id for c in clips] == [f"h36m/S1/{k}" for k in keys]
    clip = next(c for c in clips if c.id == "h36m/S1/walking_1")
    seq = raw["walking_1"]
    assert clip.poses.shape == (len(seq), 14, 3) and clip.fps == 10.0 and clip.rig == "h36m"
    np.testing.assert_array_equal(clip.frames, np.arange(len(seq)))
    readme = {"r_ankle": 3, "r_knee": 2, "r_hip": 1, "l_hip": 6, "l_knee": 7, "l_ankle": 8,
              "r_wrist": 27, "r_elbow": 26, "r_shoulder": 25, "l_shoulder": 17, "l_elbow": 18,
              "l_wrist": 19, "neck": 13, "head_top": 15}
    for name, k in readme.items():
        np.testing.assert_array_equal(clip.poses[:, J[name]], seq[:, k])


def test_load_h36m_rejects_wrong_shapes(tmp_path):
    path = tmp_path / "S0.npz"
    np.savez(path, joint_names=np.array([f"j{i}" for i in range(32)]), parents=np.zeros(32), fps=10.0,
             walking_1=np.zeros((5, 17, 3), np.float32))
    with pytest.raises(DataSourceError, match="walking_1"):
        mocap.load_h36m(path)


# --- Alignment and selection ---------------------------------------------------------

def test_align_poses_centres_torso_and_turns_hips_onto_x():
    rng = np.random.default_rng(0)
    poses = rng.normal(0, 300, (5, 14, 3))
    aligned = align_poses(poses)
    np.testing.assert_allclose(torso_centre(aligned), 0, atol=1e-9)
    hips = aligned[:, J["l_hip"]] - aligned[:, J["r_hip"]]
    np.testing.assert_allclose(hips[:, 1], 0, atol=1e-9)
    assert (hips[:, 0] > 0).all()
    # Turning about z and shifting changes nothing; the vertical is untouched.
    a = 1.2
    rz = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
    np.testing.assert_allclose(align_poses(poses @ rz.T + [100, -50, 7]), aligned, atol=1e-9)
    np.testing.assert_allclose(aligned[..., 2], poses[..., 2] - torso_centre(poses)[:, 2:], atol=1e-9)
    with pytest.raises(ShapeError):
        align_poses(poses[:, :13])


def test_select_distinct_poses_known_answer():
    poses = np.zeros((6, 14, 3))
    poses[1] += [49, 0, 0]   # every joint 49 mm from pose 0: dropped
    # pose 2 duplicates pose 0: dropped
    poses[3, 5] = [0, 51, 0]  # one joint 51 mm off: kept
    poses[4, 9] = [30, 30, 30]  # one joint 51.96 mm off (each axis only 30): kept
    poses[5, 5] = [0, 91, 0]  # 91 mm from pose 0 but 40 mm from pose 3: dropped
    np.testing.assert_array_equal(select_distinct_poses(poses), [0, 3, 4])
    # At 6 cm, poses 1-4 fall within pose 0, and pose 5 (91 mm) stands alone.
    np.testing.assert_array_equal(select_distinct_poses(poses, min_distance_mm=60), [0, 5])


def test_select_distinct_poses_rejects_nan_and_bad_arguments():
    poses = np.zeros((3, 14, 3))
    poses[1, 4, 2] = np.nan
    with pytest.raises(InvalidInputError, match="NaN"):
        select_distinct_poses(poses)
    with pytest.raises(InvalidInputError):
        select_distinct_poses(np.zeros((3, 14, 3)), min_distance_mm=0)
    with pytest.raises(ShapeError):
        select_distinct_poses(np.zeros((3, 14, 2)))


@pytest.fixture(scope="module")
def real_subset(shared_data) -> np.ndarray:
    """About 2,500 aligned real poses: part of H3.6M S1 and two CMU walks."""
    h36m = [c.poses for c in mocap.load_h36m(shared_data / "h36m" / "S1.npz")[:8]]
    walks = [mocap.load_bvh(shared_data / "cmu" / "walk" / f).poses for f in ("02_01.bvh", "35_03.bvh")]
    poses = np.concatenate(h36m + walks)
    return align_poses(poses[:: -(-len(poses) // 2500)]).astype(np.float32)


def test_selection_on_real_poses_equals_naive_greedy_and_obeys_5cm_rule(real_subset):
    poses = real_subset.astype(np.float64)
    kept = select_distinct_poses(real_subset, block_size=256)
    # Reference: the greedy rule written out naively.
    ref: list[int] = []
    for i in range(len(poses)):
        if not ref or (max_joint_distance(poses[ref], poses[i]) >= 50.0).all():
            ref.append(i)
    np.testing.assert_array_equal(kept, ref)
    assert 0 < len(kept) < len(poses)
    # Brute force over all kept pairs: each differs by >= 5 cm at some joint.
    k = poses[kept]
    for s in range(0, len(k), 200):
        d = max_joint_distance(k[s:s + 200, None], k[None])
        d[np.arange(len(d)), s + np.arange(len(d))] = np.inf
        assert d.min() >= 50.0
    # Maximal: every dropped pose is within 5 cm, at all joints, of a kept pose.
    dropped = np.setdiff1d(np.arange(len(poses)), kept)
    for s in range(0, len(dropped), 200):
        d = max_joint_distance(poses[dropped[s:s + 200], None], k[None])
        assert (d.min(axis=1) < 50.0).all()


def test_build_library_from_real_sources(shared_data):
    sources = [("h36m", shared_data / "h36m" / "S1.npz"), ("bvh", shared_data / "cmu" / "walk")]
    lib = mocap.build_library(sources)
    clips = {c.id: c for fmt, p in sources for c in mocap.iter_source(fmt, p)}
    given = {"h36m/S1": sum(len(c.frames) for i, c in clips.items() if i.startswith("h36m/")),
             "walk": sum(len(c.frames) for i, c in clips.items() if i.startswith("walk/"))}
    assert {k: v["given"] for k, v in lib.stats.items()} == given
    assert sum(v["kept"] for v in lib.stats.values()) == len(lib) == len(lib.poses) == len(lib.frames)
    assert all(0 < v["kept"] < v["given"] and v["nonfinite"] == 0 for v in lib.stats.values())
    assert lib.poses.dtype == np.float32 and lib.poses.shape[1:] == (14, 3)
    np.testing.assert_allclose(torso_centre(lib.poses), 0, atol=1e-3)
    # Every entry is its source frame, aligned.
    for i in np.linspace(0, len(lib) - 1, 25).astype(int):
        clip = clips[lib.ids[i]]
        src = clip.poses[np.flatnonzero(clip.frames == lib.frames[i])]
        np.testing.assert_allclose(lib.poses[i], align_poses(src)[0], atol=1e-3)


def test_build_library_drops_and_counts_nonfinite_poses(tmp_path):
    lines = (FIX / "cmu_minimal.bvh").read_text().splitlines()
    frame_2 = lines[-1].split()
    frame_2[34] = "nan"  # LeftShoulder's Yrotation: the left arm of frame 2 is lost
    (tmp_path / "clip.bvh").write_text("\n".join(lines[:-1] + [" ".join(frame_2)]) + "\n")
    (tmp_path / "copy.bvh").write_text((FIX / "cmu_minimal.bvh").read_text())
    lib = mocap.build_library([("bvh", tmp_path)])
    # clip.bvh: frames 1 (kept) and 2 (NaN, dropped); copy.bvh: frames 1 and 2,
    # equal to clip's frame 1, so both dropped by the 5 cm rule.
    assert lib.stats == {tmp_path.name: {"given": 4, "nonfinite": 1, "kept": 1}}
    assert lib.ids == [f"{tmp_path.name}/clip"] and lib.frames.tolist() == [1]
    assert np.isfinite(lib.poses).all()


def test_build_library_rejects_duplicate_sources():
    with pytest.raises(InvalidInputError, match="prefix"):
        mocap.build_library([("bvh", FIX / "cmu_minimal.bvh"), ("bvh", FIX / "cmu_minimal.bvh")])

