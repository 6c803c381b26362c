"""Lift real 2D-annotated photos into training samples of a run's pose classes.

    python -m services.train lift --images lsp:DIR [FORMAT:PATH ...] --classes RUN_DIR|WEIGHTS.pt --out DIR
        [--exclude-ids JSON] [--shard-size N]

Each annotated person of the image sources (LSP, COCO, MPII formats; not
mirrored, since training flips) is cut out with the DESIGN normalisation box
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

The output is a shard folder like synthesis writes (``spec.json``, shards,
``manifest.json``); a rerun of the same spec keeps the complete shards.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from shared.clustering import PoseClasses, assign_classes_2d
from shared.errors import InvalidInputError
from shared.shards import (chunk_range, claim_output, code_version, encode_jpeg, sample_label, sha256_file,
                           shard_name, ShardWriter, write_manifest)
from shared.skeleton import EVAL_JOINTS
from shared.sources import Pool, check_excluded, load_pool, read_id_list
from shared.synthesis import sample_key
from services.train.classes import load_classes
from services.train.evaluate import crop_pool_entry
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


def write_lifted_shard(path: Path, pool: Pool, entries: np.ndarray, first: int, classes: PoseClasses,
                       classes_sha: str) -> int:
    """Crop, label and write the pool entries ``entries`` as one shard (keys from ``first``)."""
    crops, gts = zip(*(crop_pool_entry(pool, int(i)) for i in entries))
    visible = np.asarray(pool.visible, bool)[entries]
    labels, fit, poses_2d, poses_3d = lift_labels(np.stack(gts), visible, classes)
    with ShardWriter(path) as writer:
        for n, i in enumerate(entries):
            lifted = {"class": int(labels[n]), "fit_px": round(float(fit[n]), 3), "classes_sha256": classes_sha}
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
         exclude_ids: str | os.PathLike | None = None, shard_size: int = 500) -> dict:
    """Write the lifted samples of the image sources to the shard folder ``out``; returns the manifest."""
    if shard_size < 1:
        raise InvalidInputError(f"shard size must be >= 1, got {shard_size}")
    classes, classes_file = read_classes(classes_path)
    classes_sha = sha256_file(classes_file)
    out = Path(out)
    spec = {"lift": {"image_sources": [{"format": f, "path": str(p)} for f, p in sources],
                     "classes_sha256": classes_sha, "exclude_ids": str(exclude_ids) if exclude_ids else None,
                     "shard_size": shard_size}}
    claim_output(out, spec)
    exclude = read_id_list(exclude_ids) if exclude_ids else None
    pool = load_pool(sources, mirror=False, exclude_ids=exclude)
    check_excluded(pool, exclude)  # held-out photos must provably stay out
    entries = usable_entries(pool)
    if not len(entries):
        raise InvalidInputError("no annotated person with enough visible joints to lift")
    num_chunks = -(-len(entries) // shard_size)
    shards = [out / shard_name(c) for c in range(num_chunks)]
    for c, shard in enumerate(shards):
        if not shard.exists():
            start, stop = chunk_range(c, shard_size, len(entries))
            write_lifted_shard(shard, pool, entries[start:stop], start, classes, classes_sha)
    counts = {"images": int(len(entries)), "shards": num_chunks, "unusable": int(len(pool) - len(entries)),
              "classes": classes.num_classes, "pool_stats": pool.stats}
    return write_manifest(out, spec, counts, shards, code_version())
