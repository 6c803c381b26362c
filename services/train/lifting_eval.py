"""Score 3D hypotheses against 3D labels: a served model's own, a lifting network's, and fixed poses.

    python -m services.train.lifting_eval --material VAL.npz --classes WEIGHTS.pt --mocap h36m:DIR/S1.npz [...]
        [--lifter LIFTER.pt] [--alpha A ...] [--tie-xy] [--retarget] [--mean-top1] [--json OUT.json]
        [--upright-cache FILE.npy] [--error-gain G] [--error-cap PX] [--against LIFTER.pt]

Over the 14 joints: PA-MPJPE (similarity Procrustes) and the MPJPE after
centring both poses on the pelvis, each for the top-1, the best of 5 and the
best of all T hypotheses; the mean error at each rank 1..5; the median bone
lengths of the top-1 against the labels'; and, paired sample by sample against
the fixed upright pose (the mean of the MoCap library, seen from the front),
the mean difference, its standard error and the share of samples won.

A lifting network's hypotheses are ordered by ``log p - alpha * log e``: the
classifier's probability p of the anchor's class and the network's expected
error e (alpha 0: the classifier's order). ``--tie-xy`` keeps only the depths
of the lifted poses and puts their x, y on the 2D answer (each pose's own
weak-perspective scale), so every hypothesis projects exactly onto the 2D branch.
``--mean-top1`` answers the score-weighted mean of the hypotheses as the top-1
(``lifting.posterior_mean_top1``); ``--retarget`` then sets the lifted poses'
segment lengths to the medians of the ``--mocap`` library (``lifting.retarget_bones``).

``--against`` compares the lifted top-1, sample by sample, with another lifting
network's under the same settings (``paired_top1``).

``--error-gain`` and ``--error-cap`` ask what a better 2D answer would buy: the
lifting network reads the label's 2D pose plus G times the 2D answer's error,
each joint's error then clipped to PX (``scaled_2d_error``). On synthetic
images that bounds what any image model could reach: an image is a function of
its label's 2D pose alone (``shared.synthesis``), so it holds no evidence of
depth beyond that 2D pose.
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from functools import partial
from pathlib import Path

import numpy as np
import torch

from services.common.cli import source_arg
from services.train.checkpoint import classes_from_checkpoint, load_checkpoint
from services.train.lifting import RETARGET_SEGMENTS, LiftNet, lift, posterior_mean_top1, retarget_bones
from services.train.lifting_train import load_lifter, load_material
from shared.camera import place_on_image, view_pose, weak_perspective_fit
from shared.metrics import pa_mpjpe
from shared.mocap import build_library
from shared.pose3d import global_rotation, median_segment_lengths, paired_comparison, pelvis_centred
from shared.skeleton import BONES, JOINTS, NUM_JOINTS

ALL_JOINTS = tuple(range(NUM_JOINTS))
RANKS = 5


def pelvis_mpjpe(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """(..., 14, 3) mm each -> (...) mm: the mean joint error after centring both on the mean of the hips."""
    return np.linalg.norm(pelvis_centred(pred) - pelvis_centred(gt), axis=-1).mean(axis=-1)


def hypothesis_errors(poses: np.ndarray, gt: np.ndarray) -> dict[str, np.ndarray]:
    """poses (N, T, 14, 3) mm, gt (N, 14, 3) mm -> {"pa", "pelvis"}: (N, T) mm each, over the 14 joints."""
    g = np.broadcast_to(np.asarray(gt, np.float64)[:, None], poses.shape)
    return {"pa": pa_mpjpe(poses, g, ALL_JOINTS), "pelvis": pelvis_mpjpe(poses, g)}


def scaled_2d_error(net_2d: np.ndarray, label_2d: np.ndarray, gain: float = 1.0,
                    cap_px: float | None = None) -> np.ndarray:
    """(N, 14, 2) px each -> (N, 14, 2) px: ``label_2d`` plus ``gain`` times the answer's error
    (``net_2d - label_2d``), each joint's error then no longer than ``cap_px`` (None: uncapped)."""
    label_2d = np.asarray(label_2d, np.float64)
    error = gain * (np.asarray(net_2d, np.float64) - label_2d)
    if cap_px is not None:
        norm = np.linalg.norm(error, axis=-1, keepdims=True)
        error = error * np.minimum(1.0, cap_px / np.maximum(norm, 1e-12))
    return (label_2d + error).astype(np.float32)


def summarise(errors: np.ndarray) -> dict[str, float | list[float]]:
    """(N, T) errors in rank order -> top-1, best of 5, best of T and the mean at ranks 1..5."""
    return {"top1": float(errors[:, 0].mean()), "best5": float(errors[:, :RANKS].min(axis=1).mean()),
            f"best{errors.shape[1]}": float(errors.min(axis=1).mean()),
            "by_rank": [round(float(errors[:, r].mean()), 2) for r in range(min(RANKS, errors.shape[1]))]}


def bone_medians(poses: np.ndarray) -> dict[str, float]:
    """(N, 14, 3) mm -> {"a-b": median length in mm} over ``skeleton.BONES``."""
    return {f"{JOINTS[a]}-{JOINTS[b]}": float(np.median(np.linalg.norm(poses[:, a] - poses[:, b], axis=-1)))
            for a, b in BONES}


def paired(model: np.ndarray, baseline: np.ndarray) -> dict[str, float]:
    """Per-sample errors (N,) of a model and a baseline -> mean difference (model - baseline), its standard
    error and the share of samples where the model's error is lower."""
    c = paired_comparison(model, baseline)
    return {"mean_diff": c["mean_difference"], "se": c["standard_error"], "won": c["share_won"]}


def paired_top1(poses: np.ndarray, baseline: np.ndarray, gt: np.ndarray) -> dict[str, dict[str, float]]:
    """The top-1 of hypotheses ``poses`` against that of ``baseline`` ((N, T, 14, 3) mm each; gt (N, 14, 3)
    mm), sample by sample: {"pa", "pelvis"}: ``paired`` (negative: ``poses`` better)."""
    ours, theirs = hypothesis_errors(poses[:, :1], gt), hypothesis_errors(baseline[:, :1], gt)
    return {k: paired(ours[k][:, 0], theirs[k][:, 0]) for k in ("pa", "pelvis")}


def upright_pose(mocap: list[tuple[str, Path]]) -> np.ndarray:
    """(14, 3) mm: the mean pose of the MoCap library, seen from the front at eye level, camera frame."""
    library = build_library(mocap)
    return view_pose(library.poses.astype(np.float64).mean(axis=0), 0.0, 0.0, 6000.0)[0]


def library_segment_lengths(mocap: list[tuple[str, Path]]) -> np.ndarray:
    """(7,) mm: the median length of each ``lifting.RETARGET_SEGMENTS`` segment over the MoCap library."""
    medians = median_segment_lengths(build_library(mocap).poses.astype(np.float64))
    return np.array([medians[name] for name in RETARGET_SEGMENTS])


@torch.no_grad()
def lifted_answers(net: LiftNet, material: dict, means_3d: np.ndarray, alpha: float = 0.0,
                   tie_xy: bool = False, batch: int = 64, lengths: np.ndarray | None = None,
                   mean_top1: bool = False) -> dict[str, np.ndarray]:
    """The lifting network's T hypotheses for each material sample, ordered as the module docstring says;
    with ``mean_top1``, the first is their score-weighted mean (``lifting.posterior_mean_top1``); with
    ``lengths`` ((7,) mm), all are then retargeted to those segment lengths (``lifting.retarget_bones``).

    Returns {"poses_3d" (N, T, 14, 3) mm, "poses_2d" (N, T, 14, 2) px (each pose's fitted projection), "order"
    (N, T) the classifier's ranks in the new order}."""
    poses, log_err = [], []
    for s in range(0, len(material["net_2d"]), batch):
        p2 = torch.from_numpy(material["net_2d"][s:s + batch].astype(np.float32))
        anchors = torch.from_numpy(means_3d[material["class_ids"][s:s + batch]].astype(np.float32))
        p3, le = lift(net, p2, anchors)
        poses.append(p3.numpy())
        log_err.append(le.numpy())
    poses_3d, log_err = np.concatenate(poses).astype(np.float64), np.concatenate(log_err)
    logits = np.log(np.maximum(material["scores"], 1e-12)) - alpha * log_err
    order = np.argsort(-logits, axis=1, kind="stable")
    take = lambda a: np.take_along_axis(a, order.reshape(order.shape + (1,) * (a.ndim - 2)), axis=1)  # noqa: E731
    poses_3d, logits = take(poses_3d), take(logits)
    if mean_top1:
        poses_3d = posterior_mean_top1(torch.from_numpy(poses_3d), torch.from_numpy(logits)).numpy()
    if lengths is not None:
        poses_3d = retarget_bones(torch.from_numpy(poses_3d), torch.from_numpy(lengths)).numpy()
    net_2d = np.broadcast_to(material["net_2d"][:, None].astype(np.float64), poses_3d.shape[:-1] + (2,))
    scale, offset = weak_perspective_fit(poses_3d, net_2d)
    if tie_xy:
        poses_3d = place_on_image(poses_3d, net_2d, scale, offset)
    poses_2d = scale[..., None, None] * poses_3d[..., :2] + offset[..., None, :]
    return {"poses_3d": poses_3d, "poses_2d": poses_2d, "order": order}


def score(name: str, poses: np.ndarray, material: dict, fixed: np.ndarray) -> dict:
    """The figures of the module docstring for hypotheses ``poses`` (N, T, 14, 3) in rank order."""
    gt = material["pose_3d"].astype(np.float64)
    errors = hypothesis_errors(poses, gt)
    fixed_pa = hypothesis_errors(np.broadcast_to(fixed, gt.shape)[:, None], gt)["pa"][:, 0]
    out = {"name": name, "pa": summarise(errors["pa"]), "pelvis": summarise(errors["pelvis"]),
           "vs_upright_pa": paired(errors["pa"][:, 0], fixed_pa), "bones": bone_medians(poses[:, 0]),
           "rank_of_best_pa": float(errors["pa"].argmin(axis=1).mean() + 1),
           "rotation": global_rotation(poses[:, 0], gt)}
    print(f"{name:40s} PA top1 {out['pa']['top1']:6.1f} best5 {out['pa']['best5']:6.1f} "
          f"ranks {out['pa']['by_rank']} | pelvis top1 {out['pelvis']['top1']:6.1f} "
          f"best5 {out['pelvis']['best5']:6.1f} | vs upright {out['vs_upright_pa']['mean_diff']:+.1f} "
          f"± {out['vs_upright_pa']['se']:.1f} won {out['vs_upright_pa']['won']:.2f} | turned "
          f"{out['rotation']['whole']:.1f} deg, rigid {out['rotation']['mpjpe_rigid']:.1f}", flush=True)
    return out


def limb_report(poses: np.ndarray, gt: np.ndarray) -> dict[str, float]:
    """Median bone length ratio (answer / label) per bone, of the top-1."""
    got, want = bone_medians(poses[:, 0]), bone_medians(gt)
    return {k: round(got[k] / want[k], 3) for k in got}


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.train.lifting_eval", description=__doc__.split("\n")[0])
    p.add_argument("--material", type=Path, required=True)
    p.add_argument("--classes", type=Path, required=True)
    p.add_argument("--mocap", nargs="+", type=source_arg, required=True, help="the upright pose's library")
    p.add_argument("--upright-cache", type=Path, help="an .npy of the upright pose, written on first use")
    p.add_argument("--lifter", type=Path)
    p.add_argument("--alpha", type=float, nargs="+", default=[0.0])
    p.add_argument("--tie-xy", action="store_true")
    p.add_argument("--retarget", action="store_true", help="segment lengths set to the --mocap library's medians")
    p.add_argument("--mean-top1", action="store_true", help="the top-1 is the score-weighted mean of all")
    p.add_argument("--error-gain", type=float, default=1.0,
                   help="the lifting network reads the label's 2D plus this times the 2D answer's error")
    p.add_argument("--error-cap", type=float, help="each joint's 2D error then clipped to this (px)")
    p.add_argument("--against", type=Path, help="another lifter, compared sample by sample")
    p.add_argument("--json", type=Path)
    return p


def main(argv: Sequence[str] | None = None) -> int:

    args = build_parser().parse_args(argv)
    torch.set_num_threads(1)
    material = load_material(args.material)
    means_3d = classes_from_checkpoint(load_checkpoint(args.classes)).means_3d
    if args.upright_cache is not None and args.upright_cache.exists():
        fixed = np.load(args.upright_cache)
    else:
        fixed = upright_pose(args.mocap)
        if args.upright_cache is not None:
            np.save(args.upright_cache, fixed)
    gt = material["pose_3d"].astype(np.float64)
    results = [score("model", material["net_3d"].astype(np.float64), material, fixed),
               score("upright pose", np.broadcast_to(fixed, gt.shape)[:, None], material, fixed)]
    results[0]["bone_ratio"] = limb_report(material["net_3d"], gt)
    if args.lifter is not None:
        net, _ = load_lifter(args.lifter)
        against = None if args.against is None else load_lifter(args.against)[0]
        lengths = library_segment_lengths(args.mocap) if args.retarget else None
        label_2d = material["pose_2d"]
        lifted_input = dict(material, net_2d=scaled_2d_error(material["net_2d"], label_2d, args.error_gain,
                                                             args.error_cap))
        print(f"the lifting network reads a 2D pose "
              f"{np.linalg.norm(lifted_input['net_2d'] - label_2d, axis=-1).mean():.2f} px from the label's")
        answer = partial(lifted_answers, material=lifted_input, means_3d=means_3d, tie_xy=args.tie_xy,
                         lengths=lengths, mean_top1=args.mean_top1)
        for alpha in args.alpha:
            answers = answer(net, alpha=alpha)
            name = (f"lifted alpha {alpha}{' tie-xy' if args.tie_xy else ''}"
                    f"{' mean-top1' if args.mean_top1 else ''}{' retargeted' if args.retarget else ''}")
            results.append(score(name, answers["poses_3d"], material, fixed))
            results[-1]["bone_ratio"] = limb_report(answers["poses_3d"], gt)
            results[-1]["paired_vs_model_pa"] = paired_top1(answers["poses_3d"], material["net_3d"].astype(np.float64),
                                                            gt)["pa"]
            proj = np.linalg.norm(answers["poses_2d"][:, 0] - lifted_input["net_2d"], axis=-1).mean()
            print(f"    top-1 fitted projection vs the 2D answer: {proj:.2f} px; bones {results[-1]['bone_ratio']}"
                  f"; vs model {results[-1]['paired_vs_model_pa']}")
            if against is not None:
                results[-1]["paired_vs_against"] = paired_top1(answers["poses_3d"],
                                                               answer(against, alpha=alpha)["poses_3d"], gt)
                print(f"    against {args.against}, top-1, sample by sample: " + "; ".join(
                    f"{k} {v['mean_diff']:+.2f} ± {v['se']:.2f} mm, lower on {v['won']:.1%}"
                    for k, v in results[-1]["paired_vs_against"].items()))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
