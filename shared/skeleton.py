"""The LSP-14 skeleton: joint order, bones, left/right permutation and mappings.

Every pose in the system is expressed in LSP-14 order (see ``JOINTS``). Left
and right are the person's own. Source skeletons map to LSP-14 through the
explicit tables below; nothing in the code assumes an index silently.
"""

from __future__ import annotations

import numpy as np

JOINTS: tuple[str, ...] = (
    "r_ankle", "r_knee", "r_hip", "l_hip", "l_knee", "l_ankle",
    "r_wrist", "r_elbow", "r_shoulder", "l_shoulder", "l_elbow", "l_wrist",
    "neck", "head_top",
)
NUM_JOINTS = len(JOINTS)
JOINT_INDEX: dict[str, int] = {name: i for i, name in enumerate(JOINTS)}

#: Kinematic tree (13 edges, 14 joints): defines "directly connected" in Eq. 2.
#: The hips hang from the shoulders of the same side, the shoulders from the neck.
BONES: tuple[tuple[int, int], ...] = tuple(
    (JOINT_INDEX[a], JOINT_INDEX[b]) for a, b in (
        ("r_ankle", "r_knee"), ("r_knee", "r_hip"), ("r_hip", "r_shoulder"),
        ("l_ankle", "l_knee"), ("l_knee", "l_hip"), ("l_hip", "l_shoulder"),
        ("r_wrist", "r_elbow"), ("r_elbow", "r_shoulder"), ("r_shoulder", "neck"),
        ("l_wrist", "l_elbow"), ("l_elbow", "l_shoulder"), ("l_shoulder", "neck"),
        ("neck", "head_top"),
    )
)

#: Segments drawn for a person (the bones plus the pelvis line).
LIMBS: tuple[tuple[int, int], ...] = BONES + ((JOINT_INDEX["r_hip"], JOINT_INDEX["l_hip"]),)

#: NEIGHBOURS[j]: joints directly connected to j in the kinematic tree.
NEIGHBOURS: tuple[tuple[int, ...], ...] = tuple(
    tuple(sorted({b for a, b in BONES if a == j} | {a for a, b in BONES if b == j}))
    for j in range(NUM_JOINTS)
)

#: FLIP_PERM[j]: the joint that j becomes in a mirrored image (left <-> right).
FLIP_PERM: np.ndarray = np.array(
    [JOINT_INDEX[n.replace("r_", "\0").replace("l_", "r_").replace("\0", "l_")] for n in JOINTS],
    dtype=np.intp,
)

#: The two limb groups whose sides an annotation can swap as a whole (crowd annotators' usual slip), each
#: with its right joints first; ``swap_sides`` exchanges a group's right and left labels.
SIDE_GROUPS: dict[str, tuple[int, ...]] = {
    group: tuple(JOINT_INDEX[n] for n in names) for group, names in (
        ("legs", ("r_ankle", "r_knee", "r_hip", "l_hip", "l_knee", "l_ankle")),
        ("arms", ("r_wrist", "r_elbow", "r_shoulder", "l_shoulder", "l_elbow", "l_wrist")),
    )
}

TORSO_JOINTS: tuple[int, ...] = tuple(JOINT_INDEX[n] for n in ("r_hip", "l_hip", "r_shoulder", "l_shoulder"))

#: The 13 joints the paper evaluates on (all but the neck).
EVAL_JOINTS: tuple[int, ...] = tuple(i for i, n in enumerate(JOINTS) if n != "neck")

#: Joint groups of the paper's Table 4, in its column order.
JOINT_GROUPS: dict[str, tuple[int, ...]] = {
    group: tuple(JOINT_INDEX[n] for n in names) for group, names in (
        ("feet", ("r_ankle", "l_ankle")),
        ("knees", ("r_knee", "l_knee")),
        ("hips", ("r_hip", "l_hip")),
        ("hands", ("r_wrist", "l_wrist")),
        ("elbows", ("r_elbow", "l_elbow")),
        ("shoulders", ("r_shoulder", "l_shoulder")),
        ("head", ("head_top",)),
    )
}

# --- Mapping tables: LSP joint name -> index in the source skeleton. -------------

#: Human3.6M 32-joint MoCap skeleton (see ../shared/data/README.md).
H36M_TO_LSP: dict[str, int] = {
    "r_ankle": 3, "r_knee": 2, "r_hip": 1, "l_hip": 6, "l_knee": 7, "l_ankle": 8,
    "r_wrist": 27, "r_elbow": 26, "r_shoulder": 25, "l_shoulder": 17, "l_elbow": 18,
    "l_wrist": 19, "neck": 13, "head_top": 15,
}

#: MPII 16 joints (MMPose order). LSP "neck" is MPII "upper_neck".
MPII_TO_LSP: dict[str, int] = {
    "r_ankle": 0, "r_knee": 1, "r_hip": 2, "l_hip": 3, "l_knee": 4, "l_ankle": 5,
    "r_wrist": 10, "r_elbow": 11, "r_shoulder": 12, "l_shoulder": 13, "l_elbow": 14,
    "l_wrist": 15, "neck": 8, "head_top": 9,
}

#: COCO 17 keypoints. COCO has no neck nor head top: sources.py derives the neck
#: as the shoulder midpoint and the head top from the face keypoints.
COCO_TO_LSP: dict[str, int] = {
    "r_ankle": 16, "r_knee": 14, "r_hip": 12, "l_hip": 11, "l_knee": 13, "l_ankle": 15,
    "r_wrist": 10, "r_elbow": 8, "r_shoulder": 6, "l_shoulder": 5, "l_elbow": 7,
    "l_wrist": 9,
}
COCO_KEYPOINTS: tuple[str, ...] = (
    "nose", "l_eye", "r_eye", "l_ear", "r_ear", "l_shoulder", "r_shoulder",
    "l_elbow", "r_elbow", "l_wrist", "r_wrist", "l_hip", "r_hip", "l_knee",
    "r_knee", "l_ankle", "r_ankle",
)


def table_to_indices(table: dict[str, int]) -> np.ndarray:
    """Turn a complete ``{lsp_name: source_index}`` table into a (14,) index array.

    Raises KeyError naming the missing LSP joints when the table is incomplete.
    """
    missing = [n for n in JOINTS if n not in table]
    if missing:
        raise KeyError(f"mapping table lacks LSP joints {missing}")
    return np.array([table[n] for n in JOINTS], dtype=np.intp)


def torso_centre(poses: np.ndarray) -> np.ndarray:
    """Mean of both hips and both shoulders.

    poses: (..., 14, D) in any unit. Returns (..., D) in the same unit.
    """
    assert poses.shape[-2] == NUM_JOINTS, poses.shape
    return poses[..., TORSO_JOINTS, :].mean(axis=-2)


def flip_joints(values: np.ndarray, axis: int = -2) -> np.ndarray:
    """Reorder per-joint values so that left and right swap names.

    values: an array whose ``axis`` has length 14, e.g. (N, 14, 2) poses with
    axis=-2 or (N, 14) visibility with axis=-1. Only the labels move:
    coordinates are not mirrored here (see ``sources.mirror_pose``).
    """
    assert values.shape[axis] == NUM_JOINTS, values.shape
    return np.take(values, FLIP_PERM, axis=axis)


def swap_sides(values: np.ndarray, group: str, axis: int = -2) -> np.ndarray:
    """Per-joint values with the right and left labels of one ``SIDE_GROUPS`` group exchanged.

    values: an array whose ``axis`` has length 14 ((N, 14, 2) poses, (N, 14)
    visibility with axis=-1); the other joints keep theirs. Only labels move,
    as in ``flip_joints``. Returns a new array; KeyError for an unknown group.
    """
    assert values.shape[axis] == NUM_JOINTS, values.shape
    perm = np.arange(NUM_JOINTS)
    joints = list(SIDE_GROUPS[group])
    perm[joints] = FLIP_PERM[joints]
    return np.take(values, perm, axis=axis)


def mirror_pose_3d(poses: np.ndarray) -> np.ndarray:
    """The left/right mirror image of camera-frame 3D poses.

    poses: (..., 14, 3) mm. The mirror negates x and swaps the left and
    right joint labels (a mirrored right wrist is a left wrist); mirroring
    twice gives the poses back. Returns a new float array of the same shape.
    """
    mirrored = np.array(poses, copy=True)
    mirrored[..., 0] = -mirrored[..., 0]
    return flip_joints(mirrored, axis=-2)


# --- BVH rigs: LSP joint name -> BVH joint name, per rig. -------------------------
# mocap.load_bvh uses the first rig whose joints all exist in a file. Per rig:
# - cmu (CMU Graphics Lab skeleton, ASF converted to BVH): "neck" is the joint
#   "Neck" (base of the ASF upperneck bone, a few cm above the shoulder joints,
#   as H3.6M's Neck); "head_top" is the End Site of "Head" (end of the ASF head
#   bone). Lengths are ASF units: 1 unit = 1/0.45 inch = 56.444 mm.
# - cc_base (Reallusion iClone / Character Creator rig, root CC_Base_Hip or
#   RL_BoneRoot): "neck" is CC_Base_NeckTwist01 (base of the neck, about 6 cm
#   above the shoulder joints). The rig has no head-top joint, nor a usable
#   End Site, so "head_top" is an End Site added to CC_Base_Head (see
#   BVH_RIG_ADDED_END_SITES): 12 cm along the head bone's own axis (local +y,
#   which this rig points from the skull base to the crown), so that it follows
#   nods and tilts. 12 cm puts the head top as far above the shoulder midpoint,
#   relative to leg length (median 0.26-0.27 of hip-to-ankle), as in H3.6M
#   and the CMU rig, which keeps poses from all sources comparable (it sits
#   about 4 cm above the rig's eyes). Lengths are cm.

#: Suffix of the joint name given to a BVH ``End Site``: ``"Head/end"`` is Head's.
BVH_END_SITE_SUFFIX = "/end"

BVH_RIGS: dict[str, dict[str, str]] = {
    "cmu": {
        "r_ankle": "RightAnkle", "r_knee": "RightKnee", "r_hip": "RightHip",
        "l_hip": "LeftHip", "l_knee": "LeftKnee", "l_ankle": "LeftAnkle",
        "r_wrist": "RightWrist", "r_elbow": "RightElbow", "r_shoulder": "RightShoulder",
        "l_shoulder": "LeftShoulder", "l_elbow": "LeftElbow", "l_wrist": "LeftWrist",
        "neck": "Neck", "head_top": "Head" + BVH_END_SITE_SUFFIX,
    },
    "cc_base": {
        "r_ankle": "CC_Base_R_Foot", "r_knee": "CC_Base_R_Calf", "r_hip": "CC_Base_R_Thigh",
        "l_hip": "CC_Base_L_Thigh", "l_knee": "CC_Base_L_Calf", "l_ankle": "CC_Base_L_Foot",
        "r_wrist": "CC_Base_R_Hand", "r_elbow": "CC_Base_R_Forearm", "r_shoulder": "CC_Base_R_Upperarm",
        "l_shoulder": "CC_Base_L_Upperarm", "l_elbow": "CC_Base_L_Forearm", "l_wrist": "CC_Base_L_Hand",
        "neck": "CC_Base_NeckTwist01", "head_top": "CC_Base_Head" + BVH_END_SITE_SUFFIX,
    },
}

#: Millimetres per BVH length unit, per rig (the unit is a property of the rig's exporter).
BVH_RIG_MM_PER_UNIT: dict[str, float] = {"cmu": 25.4 / 0.45, "cc_base": 10.0}

#: End Sites a rig lacks, added before forward kinematics:
#: rig -> {parent joint: OFFSET (3,) in file units, in the parent's frame}.
BVH_RIG_ADDED_END_SITES: dict[str, dict[str, tuple[float, float, float]]] = {
    "cc_base": {"CC_Base_Head": (0.0, 12.0, 0.0)},
}
