import numpy as np
import pytest

from shared import skeleton as sk


def test_joint_order_is_lsp():
    assert sk.JOINTS[0] == "r_ankle" and sk.JOINTS[13] == "head_top" and sk.NUM_JOINTS == 14
    assert sk.JOINT_INDEX["neck"] == 12


def test_bones_form_a_tree():
    assert len(sk.BONES) == sk.NUM_JOINTS - 1
    # Union-find: every edge joins two different components, so there is no cycle.
    parent = list(range(sk.NUM_JOINTS))

    def find(a):
        while parent[a] != a:
            a = parent[a]
        return a

    for a, b in sk.BONES:
        ra, rb = find(a), find(b)
        assert ra != rb
        parent[ra] = rb
    assert len({find(j) for j in range(sk.NUM_JOINTS)}) == 1


def test_neighbours_known_answer():
    assert sk.NEIGHBOURS[sk.JOINT_INDEX["r_knee"]] == (sk.JOINT_INDEX["r_ankle"], sk.JOINT_INDEX["r_hip"])
    assert sk.NEIGHBOURS[sk.JOINT_INDEX["head_top"]] == (sk.JOINT_INDEX["neck"],)


def test_flip_perm_swaps_sides_and_is_an_involution():
    for j, name in enumerate(sk.JOINTS):
        other = sk.JOINTS[sk.FLIP_PERM[j]]
        if name.startswith("r_"):
            assert other == "l_" + name[2:]
        elif name.startswith("l_"):
            assert other == "r_" + name[2:]
        else:
            assert other == name
    assert np.array_equal(sk.FLIP_PERM[sk.FLIP_PERM], np.arange(sk.NUM_JOINTS))


def test_swap_sides_exchanges_one_group_only():
    vis = np.arange(14)[None].repeat(2, 0)
    legs = sk.swap_sides(vis, "legs", axis=-1)[0]
    assert [sk.JOINTS[j] for j in legs[:6]] == ["l_ankle", "l_knee", "l_hip", "r_hip", "r_knee", "r_ankle"]
    np.testing.assert_array_equal(legs[6:], np.arange(6, 14))  # arms, neck and head keep their labels
    arms = sk.swap_sides(vis, "arms", axis=-1)[1]
    assert sk.JOINTS[arms[sk.JOINT_INDEX["r_wrist"]]] == "l_wrist"
    np.testing.assert_array_equal(arms[:6], np.arange(6))
    poses = np.arange(14 * 2).reshape(14, 2)
    both = sk.swap_sides(sk.swap_sides(poses, "legs"), "arms")
    np.testing.assert_array_equal(both, sk.flip_joints(poses))  # both groups swapped: the whole flip
    np.testing.assert_array_equal(sk.swap_sides(sk.swap_sides(poses, "legs"), "legs"), poses)
    with pytest.raises(KeyError):
        sk.swap_sides(poses, "wings")


def test_flip_joints_on_poses_and_visibility():
    poses = np.arange(2 * 14 * 2).reshape(2, 14, 2)
    vis = np.arange(14)[None].repeat(2, 0)
    assert np.array_equal(sk.flip_joints(sk.flip_joints(poses)), poses)
    assert sk.flip_joints(vis, axis=-1)[0, 0] == sk.JOINT_INDEX["l_ankle"]


def test_mirror_pose_3d_known_answer():
    pose = np.zeros((sk.NUM_JOINTS, 3))
    pose[sk.JOINT_INDEX["r_wrist"]] = [300.0, -100.0, 50.0]  # right wrist, to the camera's right
    mirrored = sk.mirror_pose_3d(pose[None])[0]
    # The mirror's left wrist sits where the right one was, with x negated; the rest stays at 0.
    assert np.array_equal(mirrored[sk.JOINT_INDEX["l_wrist"]], [-300.0, -100.0, 50.0])
    assert np.count_nonzero(mirrored) == 3
    assert np.array_equal(sk.mirror_pose_3d(mirrored), pose)
    assert np.array_equal(pose[sk.JOINT_INDEX["r_wrist"]], [300.0, -100.0, 50.0])  # input untouched


def test_torso_centre_known_answer():
    pose = np.zeros((14, 3))
    pose[list(sk.TORSO_JOINTS)] = [[0, 0, 0], [4, 0, 0], [0, 8, 0], [4, 8, 4]]
    assert np.allclose(sk.torso_centre(pose), [2, 4, 1])


def test_eval_joints_and_groups():
    assert len(sk.EVAL_JOINTS) == 13 and sk.JOINT_INDEX["neck"] not in sk.EVAL_JOINTS
    grouped = sorted(j for g in sk.JOINT_GROUPS.values() for j in g)
    assert grouped == sorted(sk.EVAL_JOINTS)


@pytest.mark.parametrize("table", [sk.H36M_TO_LSP, sk.MPII_TO_LSP])
def test_complete_tables(table):
    idx = sk.table_to_indices(table)
    assert idx.shape == (14,) and len(set(idx.tolist())) == 14


def test_incomplete_table_names_missing_joints():
    with pytest.raises(KeyError, match="neck"):
        sk.table_to_indices(sk.COCO_TO_LSP)
