"""A 2D-to-3D lifting network conditioned on a pose class, and its geometry (torch).

The network (after Martinez et al., "A simple yet effective baseline for 3d
human pose estimation", ICCV 2017: a residual MLP with batch norm and dropout)
reads one image's 2D pose and one pose class's anchor, and answers a 3D pose
and the error it expects of that answer:

- **2D input** (``normalise_2d``): the 14 joints in px of the 220 box, centred on
  the pelvis (the mean of the hips) and divided by their RMS spread about their
  mean, so the input is free of the box's placement and scale.
- **Anchor input** (``normalise_anchor``): the class's camera-oriented mean 3D
  pose, pelvis-centred, in metres. Each of an image's top-k classes gives its
  own anchor, so its k answers differ where the 2D leaves the 3D open (the
  depth order of the limbs, above all).
- **Output**: the 3D pose, camera frame, pelvis-centred, in metres (``lift``
  returns it in mm, torso-centred, as the served graph answers), and the log of
  its expected PA-MPJPE in mm (``log_error``), which ranks the hypotheses.

``posterior_mean_top1`` replaces the top hypothesis by the score-weighted mean
of all of them. ``retarget_bones`` sets the segment lengths of a 3D answer to given ones
(the training MoCap's medians), each segment along its own direction.

``fit_projection`` is the weak-perspective projection of each 3D answer,
fitted by least squares (one scale, one 2D offset) to the 2D pose it was lifted
from: a hypothesis's ``pose_2d``. ``procrustes_error`` is the batched PA-MPJPE
that trains the error output.
"""

from __future__ import annotations

import torch
from torch import nn

from shared.skeleton import BONES, JOINT_INDEX, NUM_JOINTS, TORSO_JOINTS

#: The segments ``retarget_bones`` sets, in its order: (parent joint, child joint, segment of
#: ``shared.pose3d.SEGMENTS``); each child hangs from a parent already placed.
RETARGET_CHAIN: tuple[tuple[int, int, str], ...] = tuple(
    (JOINT_INDEX[a], JOINT_INDEX[b], seg) for a, b, seg in (
        ("r_hip", "r_knee", "thigh"), ("r_knee", "r_ankle", "shin"),
        ("l_hip", "l_knee", "thigh"), ("l_knee", "l_ankle", "shin"),
        ("r_hip", "r_shoulder", "flank"), ("l_hip", "l_shoulder", "flank"),
        ("r_shoulder", "r_elbow", "upper_arm"), ("r_elbow", "r_wrist", "forearm"),
        ("l_shoulder", "l_elbow", "upper_arm"), ("l_elbow", "l_wrist", "forearm"),
    ))
#: The segments whose lengths ``retarget_bones`` takes, in the order of its ``lengths``.
RETARGET_SEGMENTS: tuple[str, ...] = ("hip_width", "thigh", "shin", "flank", "upper_arm", "forearm",
                                      "neck_to_head")

HIPS = (JOINT_INDEX["r_hip"], JOINT_INDEX["l_hip"])
IN_2D = NUM_JOINTS * 2
IN_ANCHOR = NUM_JOINTS * 3
MM = 1000.0  # the network's 3D unit is the metre


def pelvis(poses: torch.Tensor) -> torch.Tensor:
    """(..., 14, D) -> (..., 1, D): the mean of the two hips."""
    return poses[..., list(HIPS), :].mean(dim=-2, keepdim=True)


def normalise_2d(pose_2d: torch.Tensor) -> torch.Tensor:
    """(..., 14, 2) px -> (..., 28): pelvis-centred, divided by the joints' RMS spread about their mean."""
    centred = pose_2d - pose_2d.mean(dim=-2, keepdim=True)
    spread = centred.pow(2).sum(dim=-1).mean(dim=-1).clamp_min(1e-6).sqrt()
    out = (pose_2d - pelvis(pose_2d)) / spread[..., None, None]
    return out.flatten(-2)


def normalise_anchor(anchor_3d: torch.Tensor) -> torch.Tensor:
    """(..., 14, 3) mm -> (..., 42): pelvis-centred, in metres."""
    return ((anchor_3d - pelvis(anchor_3d)) / MM).flatten(-2)


class ResidualBlock(nn.Module):
    """Two (linear, batch norm, ReLU, dropout) layers with a skip connection: (N, W) -> (N, W)."""

    def __init__(self, width: int, dropout: float) -> None:
        super().__init__()
        self.layers = nn.Sequential(*(m for _ in range(2) for m in (
            nn.Linear(width, width), nn.BatchNorm1d(width), nn.ReLU(), nn.Dropout(dropout))))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return x + self.layers(x)


class LiftNet(nn.Module):
    """(2D pose, anchor) -> (3D pose, log expected error); see the module docstring.

    forward(x_2d (N, 28), x_anchor (N, 42)) -> (pose (N, 14, 3) m pelvis-centred,
    log_error (N,) log mm). The 3D output is the anchor plus a learnt offset.
    """

    def __init__(self, width: int = 512, blocks: int = 2, dropout: float = 0.25) -> None:
        super().__init__()
        self.width, self.blocks, self.dropout = width, blocks, dropout
        self.stem = nn.Sequential(nn.Linear(IN_2D + IN_ANCHOR, width), nn.BatchNorm1d(width), nn.ReLU(),
                                  nn.Dropout(dropout))
        self.body = nn.Sequential(*(ResidualBlock(width, dropout) for _ in range(blocks)))
        self.pose = nn.Linear(width, IN_ANCHOR)
        self.error = nn.Linear(width, 1)

    def config(self) -> dict:
        return {"width": self.width, "blocks": self.blocks, "dropout": self.dropout}

    def forward(self, x_2d: torch.Tensor, x_anchor: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        h = self.body(self.stem(torch.cat([x_2d, x_anchor], dim=-1)))
        pose = (x_anchor + self.pose(h)).unflatten(-1, (NUM_JOINTS, 3))
        return pose - pelvis(pose), self.error(h).squeeze(-1)


def lift(net: LiftNet, pose_2d: torch.Tensor, anchors_3d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Lift one 2D pose per image under each of its T anchors.

    pose_2d: (B, 14, 2) px; anchors_3d: (B, T, 14, 3) mm. Returns (poses_3d
    (B, T, 14, 3) mm, camera frame, torso-centred; log_error (B, T) log mm).
    """
    b, t = anchors_3d.shape[:2]
    x_2d = normalise_2d(pose_2d).unsqueeze(1).expand(b, t, IN_2D).reshape(b * t, IN_2D)
    pose, log_error = net(x_2d, normalise_anchor(anchors_3d).reshape(b * t, IN_ANCHOR))
    pose = pose.reshape(b, t, NUM_JOINTS, 3) * MM
    pose = pose - pose[:, :, list(TORSO_JOINTS)].mean(dim=2, keepdim=True)
    return pose, log_error.reshape(b, t)


def posterior_mean_top1(poses: torch.Tensor, logits: torch.Tensor) -> torch.Tensor:
    """The hypotheses with the first replaced by their mean under the softmax of ``logits``.

    poses: (B, T, 14, 3) mm in rank order; logits: (B, T) their ranking logits.
    The mean of the T poses weighted by ``softmax(logits)`` is the answer of
    least expected squared error, were the scores calibrated probabilities.
    Returns (B, T, 14, 3) mm: the mean, then hypotheses 2..T unchanged.
    """
    mean = (torch.softmax(logits, dim=1)[..., None, None] * poses).sum(dim=1, keepdim=True)
    return torch.cat([mean, poses[:, 1:]], dim=1)


def retarget_bones(poses: torch.Tensor, lengths: torch.Tensor) -> torch.Tensor:
    """Each pose with its segment lengths set to ``lengths``, every segment along its own direction.

    poses: (..., 14, 3) mm; lengths: (7,) mm, the ``RETARGET_SEGMENTS`` in order.
    The hips move apart or together about the pelvis (their mean) along the
    line through them; then each ``RETARGET_CHAIN`` child is put at its parent
    plus its segment's length along the segment's direction in the input; the
    neck moves with the midpoint of the shoulders, and the head top hangs
    from the neck. The shoulder width follows from the rest. Returns
    (..., 14, 3) mm, torso-centred.
    """
    length = dict(zip(RETARGET_SEGMENTS, lengths.unbind(-1)))
    unit = lambda v: v / v.norm(dim=-1, keepdim=True).clamp_min(1e-6)  # noqa: E731
    joints = list(poses.unbind(-2))
    r, l_ = HIPS
    centre, half = pelvis(poses)[..., 0, :], unit(poses[..., r, :] - poses[..., l_, :]) * length["hip_width"] / 2
    joints[r], joints[l_] = centre + half, centre - half
    for parent, child, segment in RETARGET_CHAIN:
        joints[child] = joints[parent] + unit(poses[..., child, :] - poses[..., parent, :]) * length[segment]
    rs, ls, neck, head = (JOINT_INDEX[n] for n in ("r_shoulder", "l_shoulder", "neck", "head_top"))
    joints[neck] = poses[..., neck, :] + (joints[rs] + joints[ls] - poses[..., rs, :] - poses[..., ls, :]) / 2
    joints[head] = joints[neck] + unit(poses[..., head, :] - poses[..., neck, :]) * length["neck_to_head"]
    out = torch.stack(joints, dim=-2)
    return out - out[..., list(TORSO_JOINTS), :].mean(dim=-2, keepdim=True)


def fit_projection(poses_3d: torch.Tensor, pose_2d: torch.Tensor) -> torch.Tensor:
    """Each 3D pose's weak-perspective projection fitted to a 2D pose.

    poses_3d: (..., 14, 3) mm; pose_2d: (..., 14, 2) px (broadcast against
    poses_3d). Returns (..., 14, 2) px: ``s * X[:, :2] + t`` with the scale s
    and offset t of least squares over the joints (``camera.weak_perspective_fit``).
    """
    xy = poses_3d[..., :2]
    uv = pose_2d.expand_as(xy)
    xy_mean, uv_mean = xy.mean(dim=-2, keepdim=True), uv.mean(dim=-2, keepdim=True)
    xc, uc = xy - xy_mean, uv - uv_mean
    scale = (xc * uc).sum(dim=(-2, -1)) / (xc * xc).sum(dim=(-2, -1)).clamp_min(1e-12)
    return scale[..., None, None] * xc + uv_mean


def procrustes_error(pred: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """(N, 14, 3), (N, 14, 3) -> (N,) PA-MPJPE over all 14 joints (similarity Procrustes), in pred's units."""
    p = pred - pred.mean(dim=1, keepdim=True)
    g = gt - gt.mean(dim=1, keepdim=True)
    u, s, vt = torch.linalg.svd(p.transpose(1, 2) @ g)
    d = torch.sign(torch.linalg.det(u @ vt))
    s = torch.cat([s[:, :2], (s[:, 2] * d)[:, None]], dim=1)
    u = torch.cat([u[:, :, :2], u[:, :, 2:] * d[:, None, None]], dim=2)
    scale = s.sum(dim=1) / p.pow(2).sum(dim=(1, 2)).clamp_min(1e-12)
    aligned = scale[:, None, None] * p @ (u @ vt)
    return (aligned - g).norm(dim=-1).mean(dim=-1)


def bone_lengths(poses: torch.Tensor) -> torch.Tensor:
    """(..., 14, 3) -> (..., 13): the length of each of ``skeleton.BONES``."""
    a, b = zip(*BONES)
    return (poses[..., list(a), :] - poses[..., list(b), :]).norm(dim=-1)
