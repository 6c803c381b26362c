"""A hybrid model's 2D pose on the held-out real photos under other decodes of its heatmaps.

    python -m benchmarks.flip_decodes
    python -m benchmarks.flip_decodes --weights models/default/weights.pt --lsp ../shared/data/lspet \\
        --include-ids recipes/default/val_ids.json --zoom 1.0545

Each held-out photo is cut out with the normalisation box (``services.train eval``'s
crop) and run through the network twice, as given and mirrored. The rows
decode the two passes' 2D branch heatmaps in several ways (the served graph's
own answers, with and without the flip, are two of them, from
``models.ExportGraph``; the mirrored pass alone is another), among them the
flip with the mirrored pass's limb sides set to the unmirrored pass's where the
two disagree (``sides_aligned``), and the errors are given over the 13 joints, on each
half of the photos (file order) and per group as in the paper's Table 4.
Every pass sees the crop as the served graph does, its centre enlarged by
``--zoom`` (default: the ``test_time_zoom`` of the card beside the weights, 1
without one; ``models.ExportGraph.seen``), and every decode is mapped back into the
crop (``models.unzoom``). Then the served answer's error profile per joint: mean, median, the share of
errors over ``shared.metrics.GROSS_ERROR_PX`` and their share of the sum, and how often the other
side's joint lies over ``SWAP_MARGIN_PX`` closer to the answer (a left/right
swap).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import torch

from services.train.checkpoint import graph_from_checkpoint, load_checkpoint
from services.train.graph import FLIP_SHIFT_PX, ExportGraph, unmirror_heatmaps, unzoom
from services.train.models import cell_centres, soft_argmax
from shared.camera import CROP_SIZE
from shared.crops import crop_pool_entries
from shared.metrics import GROSS_ERROR_PX, error_profile, group_errors, pose_2d_error
from shared.skeleton import FLIP_PERM, JOINTS, SIDE_GROUPS
from shared.sources import load_pool, mirror_pose, read_id_list


REPO = Path(__file__).resolve().parents[1]
SWAP_MARGIN_PX = 20.0
TEMPERATURES = (0.7, 0.85, 1.5, 2.0)
WINDOWS = (1, 3, 6)
PRIOR_SIGMAS_PX = (30.0, 60.0, 90.0)
SIDE_MARGINS_PX = (0.0, 20.0)


def windowed_soft_argmax(heatmaps: torch.Tensor, radius: int) -> torch.Tensor:
    """soft_argmax over the cells within ``radius`` (Chebyshev, cells) of each map's top cell.

    heatmaps: (B, J, h, w) scores. Returns (B, J, 2) px in the 220 box.
    """
    b, j, h, w = heatmaps.shape
    top = heatmaps.reshape(b, j, h * w).argmax(dim=-1)
    rows, cols = top // w, top % w
    near = (((torch.arange(h).view(1, 1, h, 1) - rows[..., None, None]).abs() <= radius)
            & ((torch.arange(w).view(1, 1, 1, w) - cols[..., None, None]).abs() <= radius))
    return soft_argmax(heatmaps.masked_fill(~near, float("-inf")))


def gaussian_prior(pose_2d: torch.Tensor, sigma_px: float, h: int, w: int) -> torch.Tensor:
    """Log of an isotropic Gaussian of ``sigma_px`` about each joint of ``pose_2d`` (B, J, 2) px, on the
    branch's grid of h x w cells: (B, J, h, w), to add to its scores."""
    du = cell_centres(w) - pose_2d[..., 0, None]
    dv = cell_centres(h) - pose_2d[..., 1, None]
    return -(du[..., None, :] ** 2 + dv[..., :, None] ** 2) / (2.0 * sigma_px ** 2)


def sides_aligned(scores_back: torch.Tensor, answer: torch.Tensor, answer_back: torch.Tensor,
                  margin_px: float) -> torch.Tensor:
    """The mirrored pass's scores with its sides set to the unmirrored pass's, per limb group.

    scores_back: (B, 14, h, w) the mirrored pass's scores in the image's frame (``unmirror_heatmaps``);
    answer, answer_back: (B, 14, 2) px, each pass's own answer in the image's frame. Per photo and
    ``skeleton.SIDE_GROUPS`` group, the group's right and left maps of ``scores_back`` trade places
    where ``answer_back``, sides swapped, lies over ``margin_px`` closer to ``answer`` than as it is
    (the sum of the group's six distances). Returns (B, 14, h, w).
    """
    out = scores_back.clone()
    for group in SIDE_GROUPS.values():
        same, other = list(group), list(FLIP_PERM[list(group)])
        as_is = (answer_back[:, same] - answer[:, same]).norm(dim=-1).sum(dim=1)
        swapped = (answer_back[:, other] - answer[:, same]).norm(dim=-1).sum(dim=1)
        out[:, same] = torch.where((swapped < as_is - margin_px)[:, None, None, None],
                                   scores_back[:, other], scores_back[:, same])
    return out


def joint_profiles(errors: np.ndarray, swapped: np.ndarray) -> dict[str, dict[str, float]]:
    """Per joint, from (N, 14) NaN-masked errors of the answer and of its sides swapped (px): its mean and
    ``shared.metrics.error_profile`` ({"mean", "median", "p90", "gross_share", "gross_error_share"}),
    and "swap": the share where the other side's joint lies over ``SWAP_MARGIN_PX`` closer (shares in [0, 1])."""
    profile = {}
    for j, name in enumerate(JOINTS):
        seen = ~np.isnan(errors[:, j])
        e, s = errors[seen, j], swapped[seen, j]
        profile[name] = {"mean": float(e.mean()), **error_profile(errors, joints=[j]),
                         "swap": float((s < e - SWAP_MARGIN_PX).mean())}
    return profile


def error_rows(answers: dict[str, np.ndarray], gt: np.ndarray, visible: np.ndarray) -> dict[str, dict[str, float]]:
    """Per named answer ((N, 14, 2) px) against gt (N, 14, 2) px, visible (N, 14): its 2D error (px) per
    group and over the 13 joints (``shared.metrics.group_errors``), and over the 13 on each half of the
    photos in order ("first_half", "second_half"), to show a gain is not one lucky half."""
    half, rows = len(gt) // 2, {}
    for name, pose in answers.items():
        errors = pose_2d_error(pose, gt, visible)
        rows[name] = {**group_errors(errors), "first_half": group_errors(errors[:half])["all"],
                      "second_half": group_errors(errors[half:])["all"]}
    return rows


def print_rows(title: str, rows: dict[str, dict[str, float]]) -> None:
    """``error_rows`` as a table, one line per answer."""
    groups = ("feet", "knees", "hips", "hands", "elbows", "shoulders", "head")
    print(f"{title:58s} {'all':>6s} {'1st':>6s} {'2nd':>6s} " + " ".join(f"{g:>9s}" for g in groups))
    for name, r in rows.items():
        print(f"{name:58s} {r['all']:6.2f} {r['first_half']:6.2f} {r['second_half']:6.2f} "
              + " ".join(f"{r[g]:9.1f}" for g in groups))


def held_out_crops(lsp: Path, ids: set[str]) -> tuple[torch.Tensor, np.ndarray, np.ndarray]:
    """(images (N, 3, 220, 220) float32 RGB, pose_2d (N, 14, 2) px, visible (N, 14)) of the held-out photos."""
    pool = load_pool([("lsp", lsp)], mirror=False)
    images, poses, visible, _ = crop_pool_entries(pool, [i for i, pid in enumerate(pool.ids) if pid in ids])
    return torch.from_numpy(images), poses, visible


def served_zoom(weights: Path) -> float:
    """The test-time zoom that the card beside ``weights`` (``model.json``) serves; 1 without a card."""
    card = weights.parent / "model.json"
    return float(json.loads(card.read_text()).get("test_time_zoom", 1.0)) if card.is_file() else 1.0


def parse_args() -> argparse.Namespace:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--weights", type=Path, default=REPO / "models" / "default" / "weights.pt")
    parser.add_argument("--lsp", type=Path, default=REPO.parent / "shared" / "data" / "lspet")
    parser.add_argument("--include-ids", type=Path, default=REPO / "recipes" / "default" / "val_ids.json")
    parser.add_argument("--batch-size", type=int, default=32)
    parser.add_argument("--zoom", type=float, help="test-time zoom (default: the card's beside --weights, else 1)")
    return parser.parse_args()


@torch.no_grad()
def run_passes(graphs: dict[str, ExportGraph], images: torch.Tensor, batch_size: int) -> dict[str, torch.Tensor]:
    """The served graph's two heatmap passes ("h", "h_m": as given and mirrored, as the net saw them) and
    each graph's top-1 2D answer (by name), over all images."""
    served = graphs["served"]
    parts: dict[str, list[torch.Tensor]] = {"h": [], "h_m": [], **{name: [] for name in graphs}}
    for start in range(0, len(images), batch_size):
        x = images[start:start + batch_size]
        seen = served.seen(x)
        parts["h"].append(served.net(seen, heatmaps=True)[1])
        parts["h_m"].append(served.net(torch.flip(seen, dims=[3]), heatmaps=True)[1])
        for name, graph in graphs.items():
            parts[name].append(graph(x)[3][:, 0])
    return {k: torch.cat(v) for k, v in parts.items()}


def decodes_of(out: dict[str, torch.Tensor], zoom: float) -> dict[str, torch.Tensor]:
    """The rows of the table: each decode of the passes ``run_passes`` gave, in the crop's frame (px)."""
    h, h_m = out["h"], out["h_m"]
    h_back = unmirror_heatmaps(h_m)  # the mirrored pass's scores in the image's frame
    answer = soft_argmax(h)  # the unmirrored pass's own answer
    scores = 0.5 * (h + h_back)
    shift = torch.tensor(FLIP_SHIFT_PX)
    mirrored_back = torch.from_numpy(mirror_pose(soft_argmax(h_m).numpy(), CROP_SIZE))
    class_seen = unzoom(out["class"], 1.0 / zoom)  # the class means in the frame the net saw

    def back(pose: torch.Tensor) -> torch.Tensor:  # a decode of the heatmaps, from the frame the net saw
        return unzoom(pose, zoom)

    return {
        "one pass (the graph without the flip)": out["plain"],
        "the mirrored pass alone": back(mirrored_back),
        "the flip: the two answers averaged": back(0.5 * (answer + mirrored_back)),
        "the flip: the heatmap scores averaged (the graph, served)": out["served"],
        **{f"  scores x {t}": back(soft_argmax(t * scores) + shift) for t in TEMPERATURES},
        **{f"  scores, window r = {r} cells": back(windowed_soft_argmax(scores, r) + shift) for r in WINDOWS},
        **{f"  scores + top class prior, sigma {s:.0f} px": back(soft_argmax(
            scores + gaussian_prior(class_seen, s, *scores.shape[-2:])) + shift) for s in PRIOR_SIGMAS_PX},
        **{f"  scores, the mirror's sides set to the other's, {m:.0f} px": back(soft_argmax(0.5 * (
            h + sides_aligned(h_back, answer, mirrored_back, m))) + shift)
           for m in SIDE_MARGINS_PX},
    }


def print_profile(profile: dict[str, dict[str, float]]) -> None:
    """``joint_profiles`` as a table, one line per joint."""
    print(f"\nthe served answer per joint: mean and median px, share over {GROSS_ERROR_PX:.0f} px and their share of "
          f"the sum, share where the other side's joint is over {SWAP_MARGIN_PX:.0f} px closer")
    for name, p in profile.items():
        print(f"{name:11s} {p['mean']:6.1f} {p['median']:6.1f} {100 * p['gross_share']:6.1f} % "
              f"{100 * p['gross_error_share']:6.1f} % {100 * p['swap']:6.1f} %")


def main() -> None:
    args = parse_args()
    ckpt = load_checkpoint(args.weights)
    zoom = served_zoom(args.weights) if args.zoom is None else args.zoom
    graphs = {"served": graph_from_checkpoint(ckpt, top_k=1, flip=True, zoom=zoom)[0],
              "plain": graph_from_checkpoint(ckpt, top_k=1, zoom=zoom)[0],
              "class": graph_from_checkpoint(ckpt, top_k=1, refine=False, flip=True, zoom=zoom)[0]}
    served = graphs["served"]
    if served.net.head_type != "hybrid":
        raise SystemExit(f"{args.weights} is a {served.net.head_type!r} model; this study needs the hybrid head")
    images, gt, visible = held_out_crops(args.lsp, read_id_list(args.include_ids))
    out = run_passes(graphs, images, args.batch_size)
    rows = error_rows({name: pose.numpy() for name, pose in decodes_of(out, served.zoom).items()}, gt, visible)
    print(f"{args.weights}, zoom {served.zoom:.4f}: {len(gt)} photos of {args.include_ids.name}, "
          "2D error px over the 13 joints")
    print_rows("decode", rows)
    served_np = out["served"].numpy()
    profile = joint_profiles(pose_2d_error(served_np, gt, visible),
                             pose_2d_error(served_np[:, list(FLIP_PERM)], gt, visible))
    print_profile(profile)
    print(json.dumps({"weights": str(args.weights), "zoom": served.zoom, "decodes": rows, "profile": profile}))

if __name__ == "__main__":
    main()
