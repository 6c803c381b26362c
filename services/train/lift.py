"""Lift real 2D-annotated photos into training samples of a run's pose classes.

    python -m services.train lift --images lsp:DIR [FORMAT:PATH ...] --classes RUN_DIR|WEIGHTS.pt --out DIR
        [--exclude-ids JSON] [--shard-size N] [--fix-sides MODEL_DIR [--fix-sides-px PX]]

Each annotated person of the image sources (LSP, COCO, MPII formats; not
mirrored, since training flips) is cut out with the normalisation box (docs/design.md)
of its annotation, the crop evaluation uses (``evaluate.crop_pool_entry``),
and labelled with the pose class whose mean 2D pose fits the annotation best
(``clustering.assign_classes_2d``): the sample's 3D pose is that class's mean
3D pose, its 2D pose the annotation. The joints the annotation marks
invisible take the class's mean 2D position, so that flips and camera rolls
have a whole pose to move. Each label records its source image
(``source_ids``) and the fit (``lifted``: class, fit_px, the classes file's
sha256).

Why (the paper trains on synthetic images only): the mosaics are not
photos, and a model trained on them alone transfers poorly to real crops. A
run started from a synthetic run's weights and classes (``fit --init-from``)
on these samples and synthetic shards together sees real photos as well;
the classes, and so the 3D answers, stay the synthetic run's. Photos held out
for validation are left out with --exclude-ids, and the command fails if any
of them reaches the output.

With --fix-sides MODEL, a model (the one the run starts from, say) first answers
every crop, and where the annotation with a limb group's right and left
exchanged (the legs, or the arms: ``skeleton.SIDE_GROUPS``) lies over
--fix-sides-px closer to its answer (``metrics.side_swap_gain``), that group's
sides are swapped before the class fit; the label records which
(``lifted.sides_swapped``). Crowd annotators swap sides now and then (the
paper corrected such cases by hand); this corrects only the clear ones, by the
model's judgement. The held-out photos are never lifted, so never corrected.

The output is a shard folder like synthesis writes (``spec.json``, shards,
``manifest.json``); a rerun of the same spec keeps the complete shards, and one of a finished lift
returns its manifest without cropping or asking the model again.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from shared.clustering import PoseClasses, assign_classes_2d
from shared.errors import InvalidInputError
from shared.shards import (chunk_range, claim_output, code_version, encode_jpeg, finished_manifest, sample_label,
                           sha256_file, shard_name, ShardWriter, write_manifest)
from shared.metrics import side_swap_gain
from shared.skeleton import EVAL_JOINTS, SIDE_GROUPS, swap_sides
from shared.sources import Pool, check_excluded, load_pool, read_id_list
from shared.synthesis import sample_key
from services.train.classes import load_classes
from services.train.evaluate import OnnxPredictor, Predictor, crop_pool_entries, crop_pool_entry
from services.train.fit import classes_from_checkpoint, load_checkpoint

MIN_VISIBLE = 2  # the normalisation box needs two joints


def lift_labels(poses_2d: np.ndarray, visible: np.ndarray, classes: PoseClasses
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Label annotated 2D poses with their best-fitting class.

    poses_2d: (N, 14, 2) px in the 220 box; visible: (N, 14) bool. Returns
    (labels (N,) int64, fit (N,) px, poses_2d (N, 14, 2) float32 px with the
    invisible joints taken from the class mean, poses_3d (N, 14, 3) float32
    mm: the class means).
    """
    labels, fit = assign_classes_2d(poses_2d, visible, classes)
    means_2d = classes.means_2d[labels]
    filled = np.where(np.asarray(visible, bool)[..., None], poses_2d, means_2d).astype(np.float32)
    return labels, fit, filled, classes.means_3d[labels].astype(np.float32)


def usable_entries(pool: Pool) -> np.ndarray:
    """Indices of the pool entries that can be cropped and fitted (enough visible joints)."""
    vis = np.asarray(pool.visible, bool)
    return np.flatnonzero((vis.sum(axis=1) >= MIN_VISIBLE) & vis[:, list(EVAL_JOINTS)].any(axis=1))


def sides_to_swap(predictor: Predictor, pool: Pool, entries: np.ndarray, margin_px: float,
                  batch_size: int = 64) -> dict[str, np.ndarray]:
    """{group: (len(entries),) bool}: where the annotation of a ``SIDE_GROUPS`` group, its sides swapped,
    lies over ``margin_px`` (px of the 220 crop) closer to ``predictor``'s 2D answer on the entry's crop."""
    gains = {group: [] for group in SIDE_GROUPS}
    for start in range(0, len(entries), batch_size):
        images, gts, vis, skipped = crop_pool_entries(pool, entries[start:start + batch_size])
        assert not skipped, "usable entries are croppable"
        answer = predictor.predict(images)["poses_2d"][:, 0]
        for group in SIDE_GROUPS:
            gains[group].append(side_swap_gain(answer, gts, vis, group))
    return {group: np.concatenate(g) > margin_px for group, g in gains.items()}


def swap_pool_sides(pool: Pool, entries: np.ndarray, swaps: dict[str, np.ndarray]) -> list[list[str]]:
    """Swap, in place, the sides of the pool annotations that ``swaps`` (from ``sides_to_swap``) marks;
    returns the groups swapped per entry."""
    done: list[list[str]] = [[] for _ in entries]
    for group, marked in swaps.items():
        for n in np.flatnonzero(marked):
            i = int(entries[n])
            pool.poses[i] = swap_sides(pool.poses[i], group)
            pool.visible[i] = swap_sides(pool.visible[i], group, axis=-1)
            done[n].append(group)
    return done


def write_lifted_shard(path: Path, pool: Pool, entries: np.ndarray, first: int, classes: PoseClasses,
                       classes_sha: str, swapped: Sequence[list[str]] | None = None) -> int:
    """Crop, label and write the pool entries ``entries`` as one shard (keys from ``first``); ``swapped``:
    the side groups already swapped in each entry's annotation, recorded in its label."""
    crops, gts = zip(*(crop_pool_entry(pool, int(i)) for i in entries))
    visible = np.asarray(pool.visible, bool)[entries]
    labels, fit, poses_2d, poses_3d = lift_labels(np.stack(gts), visible, classes)
    with ShardWriter(path) as writer:
        for n, i in enumerate(entries):
            lifted = {"class": int(labels[n]), "fit_px": round(float(fit[n]), 3), "classes_sha256": classes_sha}
            if swapped is not None and swapped[n]:
                lifted["sides_swapped"] = swapped[n]
            writer.write(sample_key(first + n), encode_jpeg(crops[n]),
                         sample_label(poses_2d[n], poses_3d[n], visible[n], source_ids=[pool.ids[int(i)]],
                                      lifted=lifted))
    return len(entries)


def read_classes(path: str | os.PathLike) -> tuple[PoseClasses, Path]:
    """A run directory, its classes.npz, or a checkpoint (a model's weights.pt) -> (classes, the file read)."""
    path = Path(path)
    path = path / "classes.npz" if path.is_dir() else path
    if path.suffix != ".pt":
        return load_classes(path), path
    classes = classes_from_checkpoint(load_checkpoint(path))
    if classes is None:
        raise InvalidInputError(f"{path} has no pose classes (a regressor); lift needs a class head's run")
    return classes, path


def lift(sources: list[tuple[str, Path]], classes_path: str | os.PathLike, out: str | os.PathLike,
         exclude_ids: str | os.PathLike | None = None, shard_size: int = 500,
         fix_sides: str | os.PathLike | None = None, fix_sides_px: float = 20.0) -> dict:
    """Write the lifted samples of the image sources to the shard folder ``out``; returns the manifest.

    ``fix_sides``: a model folder whose answers decide which annotations' sides to swap (over
    ``fix_sides_px`` px closer; see the module docstring)."""
    if shard_size < 1:
        raise InvalidInputError(f"shard size must be >= 1, got {shard_size}")
    if fix_sides is not None and not fix_sides_px > 0:
        raise InvalidInputError(f"--fix-sides-px must be > 0 px, got {fix_sides_px}")
    classes, classes_file = read_classes(classes_path)
    classes_sha = sha256_file(classes_file)
    predictor = OnnxPredictor(fix_sides) if fix_sides is not None else None
    out = Path(out)
    spec = {"lift": {"image_sources": [{"format": f, "path": str(p)} for f, p in sources],
                     "classes_sha256": classes_sha, "exclude_ids": str(exclude_ids) if exclude_ids else None,
                     "shard_size": shard_size}}
    if predictor is not None:
        spec["lift"]["fix_sides"] = {"model_version": predictor.card["version"], "margin_px": fix_sides_px}
    claim_output(out, spec)
    finished = finished_manifest(out, spec)
    if finished is not None:  # a rerun of a finished lift: no crops, no model pass
        return finished
    exclude = read_id_list(exclude_ids) if exclude_ids else None
    pool = load_pool(sources, mirror=False, exclude_ids=exclude)
    check_excluded(pool, exclude)  # held-out photos must provably stay out
    entries = usable_entries(pool)
    if not len(entries):
        raise InvalidInputError("no annotated person with enough visible joints to lift")
    swapped = None
    if predictor is not None:
        swaps = sides_to_swap(predictor, pool, entries, fix_sides_px)
        swapped = swap_pool_sides(pool, entries, swaps)
    num_chunks = -(-len(entries) // shard_size)
    shards = [out / shard_name(c) for c in range(num_chunks)]
    for c, shard in enumerate(shards):
        if not shard.exists():
            start, stop = chunk_range(c, shard_size, len(entries))
            write_lifted_shard(shard, pool, entries[start:stop], start, classes, classes_sha,
                               swapped[start:stop] if swapped is not None else None)
    counts = {"images": int(len(entries)), "shards": num_chunks, "unusable": int(len(pool) - len(entries)),
              "classes": classes.num_classes, "pool_stats": pool.stats}
    if predictor is not None:
        counts["sides_swapped"] = {group: int(marked.sum()) for group, marked in swaps.items()}
    return write_manifest(out, spec, counts, shards, code_version())
