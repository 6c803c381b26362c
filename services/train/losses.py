"""The training losses: the class cross-entropy, the 2D branch's L1 and heatmap terms, the regression MSE."""

from __future__ import annotations

import torch
from torch import nn

from services.train.config import POSE_2D_WEIGHT
from services.train.models import CLASS_HEADS, cell_centres, encode_regression_targets, join_heads, split_hybrid
from shared.camera import CROP_SIZE


def joint_l1(pred: torch.Tensor, target: torch.Tensor, visible: torch.Tensor) -> torch.Tensor:
    """Mean over the visible joints of |du| + |dv| in units of the 220 box side.

    pred, target: (B, 14, 2) px; visible: (B, 14) bool. Returns a scalar.
    """
    weight = visible.to(pred.dtype)
    per_joint = (pred - target).abs().sum(dim=-1) / CROP_SIZE
    return (per_joint * weight).sum() / weight.sum().clamp(min=1.0)


#: The spread of ``heatmap_ce``'s target about an annotated joint, in cells of the 2D branch's grid.
HEATMAP_SIGMA_CELLS = 1.0


def heatmap_ce(heatmaps: torch.Tensor, target: torch.Tensor, visible: torch.Tensor,
               sigma_cells: float = HEATMAP_SIGMA_CELLS, size: float = CROP_SIZE) -> torch.Tensor:
    """Mean over the visible joints inside the box of the cross-entropy of each heatmap's softmax over
    its cells against a Gaussian of ``sigma_cells`` about the joint (normalised over the cells).

    heatmaps: (B, 14, h, w) scores over cells tiling a ``size`` px square (``models.soft_argmax``);
    target: (B, 14, 2) px; visible: (B, 14) bool. Returns a scalar, nats (a uniform heatmap scores
    log(h w); no heatmap scores below the target's own entropy).
    """
    b, j, h, w = heatmaps.shape
    log_p = torch.log_softmax(heatmaps.float().reshape(b, j, h * w), dim=-1)
    target = target.float()
    du = (cell_centres(w, size, target) - target[..., 0, None]) / (size / w)  # (B, 14, w) cells
    dv = (cell_centres(h, size, target) - target[..., 1, None]) / (size / h)  # (B, 14, h)
    d2 = du[..., None, :] ** 2 + dv[..., :, None] ** 2  # (B, 14, h, w)
    q = torch.softmax(-d2.reshape(b, j, h * w) / (2.0 * sigma_cells ** 2), dim=-1)
    inside = visible & (target >= 0).all(dim=-1) & (target < size).all(dim=-1)
    weight = inside.to(log_p.dtype)
    return (-(q * log_p).sum(dim=-1) * weight).sum() / weight.sum().clamp(min=1.0)


def batch_loss(net: nn.Module, head: str, batch: dict, device: torch.device,
               pose_2d_weight: float = POSE_2D_WEIGHT, out: torch.Tensor | None = None,
               autocast: torch.dtype | None = None, heatmap_weight: float = 0.0,
               heatmaps: torch.Tensor | None = None) -> tuple[torch.Tensor, dict]:
    """The loss of one stream batch: cross-entropy over the K classes (plus, for the hybrid
    head, ``pose_2d_weight`` times the 2D branch's ``joint_l1`` and ``heatmap_weight`` times its
    ``heatmap_ce``), or the MSE of the normalised 70-D regression target. ``out`` (and for the
    heatmap term ``heatmaps``): the net's output for the batch, when already run (``heatmaps=True``
    and ``join_heads``); ``autocast``: run the net under autocast to this dtype
    (``resolve_precision``); the loss is computed in float32 either way.
    Returns (loss, {"accuracy"} for the class heads, and "joint_l1", and "heatmap_ce")."""
    with_heatmaps = head == "hybrid" and heatmap_weight > 0
    if out is None:
        with torch.autocast(device.type, dtype=autocast or torch.bfloat16, enabled=autocast is not None):
            images = batch["image"].to(device, non_blocking=True).float()
            if with_heatmaps:
                layer, heatmaps = net(images, heatmaps=True)
                out = join_heads(layer, heatmaps)
            else:
                out = net(images)
    out = out.float()
    if head in CLASS_HEADS:
        logits, pose_2d = split_hybrid(out) if head == "hybrid" else (out, None)
        target = batch["label"].to(device)
        # Soft targets where the stream gives them (lifted photos), else the one class.
        loss = nn.functional.cross_entropy(logits, batch["target"].to(device) if "target" in batch else target)
        extra = {"accuracy": float((logits.argmax(1) == target).float().mean())}
        if pose_2d is not None:
            l1 = joint_l1(pose_2d, batch["pose_2d"].to(device), batch["visible"].to(device))
            loss = loss + pose_2d_weight * l1
            extra["joint_l1"] = float(l1.detach())
        if with_heatmaps:
            if heatmaps is None:
                raise ValueError("the heatmap loss needs the 2D branch's heatmaps beside the output")
            ce = heatmap_ce(heatmaps, batch["pose_2d"].to(device), batch["visible"].to(device))
            loss = loss + heatmap_weight * ce
            extra["heatmap_ce"] = float(ce.detach())
        return loss, extra
    target = encode_regression_targets(batch["pose_3d"].to(device), batch["pose_2d"].to(device))
    return nn.functional.mse_loss(out, target), {}
