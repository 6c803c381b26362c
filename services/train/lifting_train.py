"""Train the class-conditioned lifting network (``services.train.lifting``) on a model's real 2D errors.

    python -m services.train.lifting_train --material TRAIN.npz [MORE.npz ...] --classes WEIGHTS.pt
        --mocap h36m:DIR/S1.npz [...] --out LIFTER.pt [--val VAL.npz] [--steps N] [--seed S]

Each batch is half **real** and half **augmented**:

- real: one image of the material (``services.train.lifting_data``: a served
  model's 2D answer and top-T classes on a synthetic image), under the anchor of
  one of its T classes drawn at random, with the image's 3D label as target;
- augmented: a pose of the MoCap sources seen from a random view of the
  synthesis cameras (``camera.view_pose``), its exact projection plus the 2D
  error of a random real image (answer minus label, joint by joint, px in the
  220 box) times a gain drawn uniformly in ``--error-scale`` (a model errs more
  on photos it never saw than on the material's), under the anchor of one of the T classes whose mean 2D pose fits that
  2D best (weak perspective; a stand-in for the classifier's choice).

The loss is the mean joint error of the pelvis-centred 3D answer (metres),
plus ``bone_weight`` times the mean absolute error of its 13 bone lengths, plus
``error_weight`` times the squared error of the network's log expected error
against the log of its answer's actual PA-MPJPE (mm, no gradient into the pose).
Adam with a cosine decay of the learning rate. The weights file holds the
network's config and state and the anchors' classes' sha256.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import torch

from services.common.cli import source_arg
from services.train.checkpoint import classes_from_checkpoint, load_checkpoint
from services.train.lifting import (MM, LiftNet, bone_lengths, normalise_2d, normalise_anchor, pelvis,
                                    procrustes_error)
from shared.camera import sample_views, view_pose
from shared.mocap import build_library


def class_fit_costs(poses_2d: np.ndarray, means_2d: np.ndarray) -> np.ndarray:
    """(N, 14, 2) px, (K, 14, 2) px -> (N, K): the squared residual of the best weak-perspective
    (scale + offset) map of each class mean 2D pose onto each pose, per unit squared spread of the pose."""
    p = (poses_2d - poses_2d.mean(axis=1, keepdims=True)).reshape(len(poses_2d), -1)
    q = (means_2d - means_2d.mean(axis=1, keepdims=True)).reshape(len(means_2d), -1)
    pp = (p * p).sum(axis=1, keepdims=True)
    cross = p @ q.T
    return (pp - cross ** 2 / np.maximum((q * q).sum(axis=1), 1e-12)[None]) / np.maximum(pp, 1e-12)


def augmented_set(mocap: list[tuple[str, Path]], num: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """``num`` (pose, random view) pairs of the MoCap sources: (poses_3d (num, 14, 3) mm camera frame
    torso-centred, poses_2d (num, 14, 2) px in the 220 box: the exact projections)."""
    library = build_library(mocap)
    rng = np.random.default_rng(seed)
    picks = rng.integers(0, len(library), num)
    azimuth, elevation, distance = sample_views(rng, num)
    out_3d, out_2d = np.empty((num, 14, 3), np.float32), np.empty((num, 14, 2), np.float32)
    for n, k in enumerate(picks):
        out_3d[n], out_2d[n], _ = view_pose(np.asarray(library.poses[k], np.float64), azimuth[n], elevation[n],
                                            distance[n])
    return out_3d, out_2d


class Batches:
    """Draws the half real, half augmented batches of the module docstring (numpy, then torch)."""

    def __init__(self, material: dict, aug_3d: np.ndarray, aug_2d: np.ndarray, means_3d: np.ndarray,
                 means_2d: np.ndarray, seed: int, error_scale: tuple[float, float] = (1.0, 1.0),
                 aug_choices: int = 50) -> None:
        self.m = material
        self.residuals = (material["net_2d"] - material["pose_2d"]).astype(np.float32)
        self.error_scale = error_scale
        self.aug_3d, self.aug_2d = aug_3d, aug_2d
        self.means_3d, self.means_2d = means_3d.astype(np.float32), means_2d.astype(np.float32)
        self.aug_choices = aug_choices
        self.rng = np.random.default_rng(seed)

    def draw(self, size: int) -> dict[str, torch.Tensor]:
        half = size // 2
        i = self.rng.integers(0, len(self.m["pose_3d"]), half)
        ranks = self.rng.integers(0, self.m["class_ids"].shape[1], half)
        real_2d, real_3d = self.m["net_2d"][i], self.m["pose_3d"][i]
        real_cls = self.m["class_ids"][i, ranks]
        j = self.rng.integers(0, len(self.aug_3d), size - half)
        gain = self.rng.uniform(*self.error_scale, (size - half, 1, 1)).astype(np.float32)
        aug_2d = self.aug_2d[j] + gain * self.residuals[self.rng.integers(0, len(self.residuals), size - half)]
        best = np.argsort(class_fit_costs(aug_2d, self.means_2d), axis=1)[:, :self.aug_choices]
        aug_cls = best[np.arange(len(j)), self.rng.integers(0, self.aug_choices, len(j))]
        pose_2d = np.concatenate([real_2d, aug_2d])
        classes = np.concatenate([real_cls, aug_cls])
        return {"pose_2d": torch.from_numpy(pose_2d.astype(np.float32)),
                "anchor": torch.from_numpy(self.means_3d[classes]),
                "pose_3d": torch.from_numpy(np.concatenate([real_3d, self.aug_3d[j]]).astype(np.float32))}


def loss_terms(net: LiftNet, batch: dict[str, torch.Tensor], bone_weight: float, error_weight: float
               ) -> tuple[torch.Tensor, dict[str, float]]:
    """The training loss of the module docstring on one batch, and its parts (mm) for the log."""
    pred, log_error = net(normalise_2d(batch["pose_2d"]), normalise_anchor(batch["anchor"]))
    gt = batch["pose_3d"] / MM
    gt = gt - pelvis(gt)
    joint = (pred - gt).norm(dim=-1).mean()
    bone = (bone_lengths(pred) - bone_lengths(gt)).abs().mean()
    pa = procrustes_error(pred.detach().double(), gt.double()).float() * MM
    err = (log_error - pa.clamp_min(1.0).log()).pow(2).mean()
    loss = joint + bone_weight * bone + error_weight * err
    parts = {"mpjpe": joint.item() * MM, "bone": bone.item() * MM, "pa": pa.mean().item(), "err": err.item()}
    return loss, parts


def train(batches: Batches, steps: int, lr: float = 1e-3, batch_size: int = 256, bone_weight: float = 1.0,
          error_weight: float = 0.01, seed: int = 0, width: int = 512, blocks: int = 2, dropout: float = 0.25,
          log_every: int = 500) -> LiftNet:
    """Train a LiftNet on ``batches`` for ``steps`` steps; returns it in eval mode."""
    torch.manual_seed(seed)
    net = LiftNet(width, blocks, dropout)
    opt = torch.optim.Adam(net.parameters(), lr=lr)
    sched = torch.optim.lr_scheduler.LambdaLR(opt, lambda s: 0.5 * (1 + math.cos(math.pi * min(s / steps, 1.0))))
    net.train()
    for step in range(1, steps + 1):
        loss, parts = loss_terms(net, batches.draw(batch_size), bone_weight, error_weight)
        opt.zero_grad()
        loss.backward()
        opt.step()
        sched.step()
        if step % log_every == 0 or step == steps:
            print(f"step {step}: " + ", ".join(f"{k} {v:.2f}" for k, v in parts.items()), flush=True)
    return net.eval()


def save_lifter(net: LiftNet, path: str | os.PathLike, info: dict) -> None:
    """Write the network's config, state and ``info`` to ``path`` (atomically)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}.tmp-{os.getpid()}")
    torch.save({"config": net.config(), "state": net.state_dict(), "info": info}, tmp)
    os.replace(tmp, path)


def load_lifter(path: str | os.PathLike) -> tuple[LiftNet, dict]:
    """The network of a ``save_lifter`` file, in eval mode, and its info."""
    saved = torch.load(path, map_location="cpu", weights_only=True)
    net = LiftNet(**saved["config"])
    net.load_state_dict(saved["state"])
    return net.eval(), saved["info"]


def load_material(path: str | os.PathLike) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as data:
        return {k: data[k] for k in data.files}


def load_materials(paths: Sequence[str | os.PathLike]) -> dict[str, np.ndarray]:
    """The samples of several material files, one after another; they must come from one model version.

    A file's scalars (its model version, the hash of its photo list, whether its photos were disguised)
    are kept as they are when the files agree, else as the (files,) array of each file's; a key that
    some file lacks is left out."""
    parts = [load_material(p) for p in paths]
    versions = {str(m["model_version"]) for m in parts}
    if len(versions) != 1:
        raise SystemExit(f"error: the material files come from several model versions: {sorted(versions)}")

    def joined(key: str) -> np.ndarray:
        values = [m[key] for m in parts]
        if values[0].ndim:
            return np.concatenate(values)
        return values[0] if len({v.item() for v in values}) == 1 else np.stack(values)
    return {k: joined(k) for k in parts[0] if all(k in m for m in parts)}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.train.lifting_train", description=__doc__.split("\n")[0])
    p.add_argument("--material", type=Path, nargs="+", required=True)
    p.add_argument("--classes", type=Path, required=True, help="a model's weights.pt (its pose classes)")
    p.add_argument("--mocap", nargs="+", type=source_arg, required=True)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--augmented", type=int, default=200_000)
    p.add_argument("--steps", type=int, default=10_000)
    p.add_argument("--lr", type=float, default=1e-3)
    p.add_argument("--batch-size", type=int, default=256)
    p.add_argument("--bone-weight", type=float, default=1.0)
    p.add_argument("--error-scale", type=float, nargs=2, default=(1.0, 1.0), metavar=("LO", "HI"),
                   help="the real 2D errors added to the augmented poses are scaled by a factor uniform in [LO, HI]")
    p.add_argument("--augmented-cache", type=Path, help="an npz of the augmented set, written on first use")
    p.add_argument("--width", type=int, default=512)
    p.add_argument("--blocks", type=int, default=2)
    p.add_argument("--dropout", type=float, default=0.25)
    p.add_argument("--seed", type=int, default=0)
    return p


def main(argv: Sequence[str] | None = None) -> int:

    args = build_parser().parse_args(argv)
    torch.set_num_threads(1)
    classes = classes_from_checkpoint(load_checkpoint(args.classes))
    material = load_materials(args.material)
    if args.augmented_cache is not None and args.augmented_cache.exists():
        cached = load_material(args.augmented_cache)
        aug_3d, aug_2d = cached["pose_3d"], cached["pose_2d"]
    else:
        aug_3d, aug_2d = augmented_set(args.mocap, args.augmented, args.seed)
        if args.augmented_cache is not None:
            np.savez(args.augmented_cache, pose_3d=aug_3d, pose_2d=aug_2d)
    batches = Batches(material, aug_3d, aug_2d, classes.means_3d, classes.means_2d, args.seed,
                      tuple(args.error_scale))
    net = train(batches, args.steps, args.lr, args.batch_size, args.bone_weight, seed=args.seed,
                width=args.width, blocks=args.blocks, dropout=args.dropout)
    save_lifter(net, args.out, {"args": {k: str(v) for k, v in vars(args).items()},
                                "model_version": str(material["model_version"]),
                                "material_disguised": str(material.get("disguised", "not recorded"))})
    print(f"wrote {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
