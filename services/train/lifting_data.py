"""The lifting network's training material: a served model's real 2D answers on synthetic images.

    python -m services.train.lifting_data --model MODEL_DIR --mocap h36m:DIR/S1.npz [...] --images lsp:DIR
        (--exclude-ids JSON [--lifted-split exclude|only|keep] | --include-ids JSON) [--pool-photos N]
        [--disguise-photos] --num-poses N --seed S --out FILE.npz
    python -m services.train.lifting_data --model MODEL_DIR --shards SHARD_DIR --out FILE.npz

Poses of the given MoCap sources (the 5 cm rule of ``mocap.build_library``) are
drawn without replacement, each seen from one random view of the synthesis
cameras (``camera.sample_views``) and rendered by the synthesis engine from the
photos of the image sources less ``--exclude-ids`` (the held-out validation
photos). The photos whose lifted samples fall in a fine-tuning run's validation
split (``lifted_split_ids``) are left out too (``--lifted-split exclude``), so
that neither validation set reaches training material; ``--lifted-split only``
renders from those photos alone, for a validation set on photos the model did
not fit in its real-photo training (its synthetic training images were pasted
from them all the same). ``--include-ids`` renders from the listed photos
alone: the held-out validation photos, which the model never saw in any form,
for a validation set in the regime of photos new to it. ``--pool-photos N``
renders each chunk of poses from its own random N photos: a held-out pool is
small (500 photos), and its composites coarser. ``--disguise-photos`` changes
each photo's colours and sharpness first (``augment.disguise_photo``): the model
then errs in 2D on training photos about as on photos it never saw (a lifting
network trained on such material does worse: docs/lifting.md). The model (its ONNX graph,
test-time flip and zoom included) answers every image; the file keeps, per
image, the label and the answer:

- ``pose_3d`` (N, 14, 3) mm, camera frame, torso-centred; ``pose_2d`` (N, 14, 2) px
  (the label's projection, in the 220 box); ``mocap_ids`` (N,) str;
- ``net_2d`` (N, 14, 2) px: the model's 2D answer (its top-1 ``poses_2d``);
- ``class_ids``, ``scores`` (N, T): its top-T classes and probabilities;
- ``net_3d`` (N, T, 14, 3) mm: its 3D hypotheses, to score the model itself.

Written atomically; the file is material for ``services.train.lifting``, never
a shard for ``fit``.
"""

from __future__ import annotations

import argparse
import hashlib
import os
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from shared.camera import sample_views, view_pose
from shared.matching import build_index
from shared.mocap import build_library
from shared.shards import decode_jpeg, iter_shard, list_shards
from shared.sources import load_pool, load_pool_of, read_id_list
from shared.synthesis import sample_key, synthesize
from services.common.cli import source_arg
from services.train.augment import disguise_photo
from services.train.labels import in_split
from services.train.predictors import OnnxPredictor
from services.train.lift import usable_entries

#: The per-sample arrays of a material file, in the order of the module docstring.
MATERIAL_KEYS = ("pose_3d", "pose_2d", "mocap_ids", "net_2d", "class_ids", "scores", "net_3d")
LIFT_SHARD_SIZE = 500  # recipes/default/config.json's lift.shard_size
LIFT_VAL_FRACTION = 0.05  # fit's default validation fraction


def lifted_split_ids(sources: list[tuple[str, Path]], exclude: set[str] | None, split: str = "val",
                     shard_size: int = LIFT_SHARD_SIZE, val_fraction: float = LIFT_VAL_FRACTION,
                     folder: str = "lifted") -> set[str]:
    """The photo ids whose lifted samples ``lift`` would put in ``fit``'s ``split``.

    ``lift`` writes the usable entries of the pool (less ``exclude``) in order,
    ``shard_size`` a shard, keyed ``sample_key(n)``; ``fit`` splits a sample
    without a MoCap label by its key (``data.in_split``).
    """
    pool = load_pool(sources, mirror=False, exclude_ids=exclude)
    ids = set()
    for n, i in enumerate(usable_entries(pool)):
        key = f"{folder}/shard-{n // shard_size:05d}/{sample_key(n)}"
        if in_split({}, key, split, val_fraction):
            ids.add(pool.ids[int(i)])
    return ids


def draw_views(num: int, seed: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(num,) azimuth, elevation (degrees) and distance (mm) of one random view per pose."""
    return sample_views(np.random.default_rng(seed), num)


def render(library, index, picks: np.ndarray, seed: int) -> tuple[list, np.ndarray]:
    """Synthesise one image per library pose ``picks`` (views from ``seed``).

    Returns (samples, images (N, 3, 220, 220) float32 RGB 0..255)."""
    azimuth, elevation, distance = draw_views(len(picks), seed)
    samples, images = [], []
    for n, k in enumerate(picks):
        pose_3d, _, camera = view_pose(np.asarray(library.poses[k], np.float64), azimuth[n], elevation[n],
                                       distance[n])
        sample = synthesize(pose_3d, camera, index, np.random.default_rng([seed, n]),
                            mocap_id=library.ids[k], frame=int(library.frames[k]))
        samples.append(sample)
        images.append(sample.image[:, :, ::-1].transpose(2, 0, 1))
    return samples, np.stack(images).astype(np.float32)


def photo_ids(images: list[tuple[str, Path]], exclude: set[str] | None) -> list[str]:
    """The ids of the annotated photos of the image sources less ``exclude``, in pool order."""
    return list(load_pool(images, mirror=False, exclude_ids=exclude).ids)


def material_photos(images: list[tuple[str, Path]], exclude: set[str], lifted_split: str = "exclude",
                    include: set[str] | None = None) -> list[str]:
    """The photo ids to render from, in pool order: those of ``include`` when given, else all less
    ``exclude`` with the lifted validation split's photos left out, kept alone or kept (``lifted_split``:
    "exclude", "only" or "keep"; ``lifted_split_ids``)."""
    if include is not None:
        return [i for i in photo_ids(images, None) if i in include]
    if lifted_split == "keep":
        return photo_ids(images, exclude)
    split = lifted_split_ids(images, exclude)
    if lifted_split == "only":
        return [i for i in photo_ids(images, exclude) if i in split]
    return photo_ids(images, exclude | split)


def subset_index(images: list[tuple[str, Path]], photos: list[str], keep: np.ndarray,
                 disguise: np.random.Generator | None = None):
    """The synthesis index of the photos ``photos[keep]`` and of no other photo of the sources (mirrored,
    as synthesis uses them); with ``disguise``, each photo is first ``augment.disguise_photo``'d with it."""
    pool = load_pool_of(images, {photos[int(i)] for i in keep})
    if disguise is not None:
        pool.images[:] = [disguise_photo(image, disguise) for image in pool.images]
    return build_index(pool)


def collect(model_dir: Path, mocap: list[tuple[str, Path]], images: list[tuple[str, Path]],
            photos: list[str], num_poses: int, seed: int, pool_photos: int | None = None,
            chunk: int = 256, batch_size: int = 32, disguise: bool = False) -> dict[str, np.ndarray]:
    """The material of the module docstring, as arrays, rendered from the photos ``photos`` only.

    ``pool_photos``: each ``chunk`` of poses is rendered from its own random subset of that many photos
    (the size of a validation pool, whose composites are coarser than a full pool's); None: all.
    ``disguise``: the photos are ``augment.disguise_photo``'d first (``--disguise-photos``); the poses,
    views and photo subsets stay those of the same seed without it."""
    library = build_library(mocap)
    predictor = OnnxPredictor(model_dir, threads=1)
    rng = np.random.default_rng(seed)
    disguise_rng = np.random.default_rng([seed, 1]) if disguise else None
    picks = rng.permutation(len(library))[:num_poses]
    parts: dict[str, list] = {k: [] for k in MATERIAL_KEYS}
    index = None
    for start in range(0, len(picks), batch_size):
        if index is None or (pool_photos is not None and start % chunk == 0):
            size = len(photos) if pool_photos is None else min(pool_photos, len(photos))
            index = subset_index(images, photos, rng.choice(len(photos), size, replace=False), disguise_rng)
        samples, batch = render(library, index, picks[start:start + batch_size], seed * 100_000 + start)
        add_answers(parts, np.stack([s.pose_3d for s in samples]), np.stack([s.pose_2d for s in samples]),
                    np.array([s.mocap_id for s in samples]), predictor.predict(batch))
        print(f"{start + len(samples)}/{len(picks)} images", flush=True)
    return joined(parts, predictor)


def material_from_shards(model_dir: Path, shard_dir: Path, batch_size: int = 32) -> dict[str, np.ndarray]:
    """The material of the module docstring for the samples of a synthesis shard folder (``shards.list_shards``)."""
    predictor = OnnxPredictor(model_dir, threads=1)
    parts: dict[str, list] = {k: [] for k in MATERIAL_KEYS}

    def flush(images: list, labels: list) -> None:
        out = predictor.predict(np.stack(images).astype(np.float32))
        add_answers(parts, np.array([lb["pose_3d"] for lb in labels], np.float32),
                    np.array([lb["pose_2d"] for lb in labels], np.float32),
                    np.array([lb["mocap"]["id"] for lb in labels]), out)
        images.clear()
        labels.clear()

    images, labels = [], []
    for shard in list_shards(shard_dir):
        for _, jpeg, label in iter_shard(shard):
            images.append(decode_jpeg(jpeg)[:, :, ::-1].transpose(2, 0, 1))
            labels.append(label)
            if len(images) == batch_size:
                flush(images, labels)
    if images:
        flush(images, labels)
    return joined(parts, predictor)


def add_answers(parts: dict[str, list], pose_3d: np.ndarray, pose_2d: np.ndarray, mocap_ids: np.ndarray,
                out: dict[str, np.ndarray]) -> None:
    """One batch of B samples appended to the material's ``parts`` ({MATERIAL_KEYS: lists}): its labels
    (pose_3d (B, 14, 3) mm, pose_2d (B, 14, 2) px, mocap_ids (B,)) and the model's answers ``out``
    (``OnnxPredictor.predict``)."""
    for key, value in (("pose_3d", pose_3d), ("pose_2d", pose_2d), ("mocap_ids", mocap_ids),
                       ("net_2d", out["poses_2d"][:, 0]), ("class_ids", out["class_ids"]),
                       ("scores", out["scores"]), ("net_3d", out["poses_3d"].astype(np.float32))):
        parts[key].append(value)


def joined(parts: dict[str, list], predictor: OnnxPredictor) -> dict[str, np.ndarray]:
    """The material's arrays: ``parts`` concatenated, and the answering model's version."""
    arrays = {k: np.concatenate(v) for k, v in parts.items()}
    arrays["model_version"] = np.array(predictor.card["version"])
    return arrays


def save_npz(path: str | os.PathLike, arrays: dict[str, np.ndarray]) -> None:
    """Write ``arrays`` to ``path`` (.npz) atomically."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.stem}.tmp-{os.getpid()}.npz")
    np.savez(tmp, **arrays)
    os.replace(tmp, path)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m services.train.lifting_data", description=__doc__.split("\n")[0])
    p.add_argument("--model", type=Path, required=True)
    p.add_argument("--shards", type=Path, help="answer the samples of this shard folder instead of rendering")
    p.add_argument("--mocap", nargs="+", type=source_arg)
    p.add_argument("--images", nargs="+", type=source_arg)
    photos = p.add_mutually_exclusive_group()
    photos.add_argument("--exclude-ids", type=Path)
    photos.add_argument("--include-ids", type=Path, help="render from these photos only (no --lifted-split)")
    p.add_argument("--lifted-split", choices=("exclude", "only", "keep"),
                   help="the photos of the lifted validation split: left out (the default), the only ones, or kept")
    p.add_argument("--pool-photos", type=int, default=None, help="render each chunk from this many photos")
    p.add_argument("--disguise-photos", action="store_true",
                   help="change each photo's colours and sharpness first, so that the model errs as on new photos")
    p.add_argument("--num-poses", type=int)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, required=True)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.include_ids is not None and args.lifted_split is not None:
        parser.error("--include-ids names the photos itself: give no --lifted-split with it")
    lifted_split = args.lifted_split or "exclude"
    if args.shards is not None:  # a finished shard folder (a validation shard, say): the model's answers only
        save_npz(args.out, material_from_shards(args.model, args.shards))
        print(f"wrote the answers on {args.shards} to {args.out}")
        return 0
    include = None if args.include_ids is None else set(read_id_list(args.include_ids))
    exclude = set() if args.exclude_ids is None else set(read_id_list(args.exclude_ids))
    photos = material_photos(args.images, exclude, lifted_split, include)
    which = f"those of {args.include_ids}" if include is not None else f"lifted validation split: {lifted_split}"
    print(f"rendering from {len(photos)} photos ({which})", flush=True)
    arrays = collect(args.model, args.mocap, args.images, photos, args.num_poses, args.seed, args.pool_photos,
                     disguise=args.disguise_photos)
    arrays["photos_sha256"] = np.array(hashlib.sha256("\n".join(sorted(photos)).encode()).hexdigest())
    arrays["disguised"] = np.array(args.disguise_photos)
    save_npz(args.out, arrays)
    print(f"wrote {len(arrays['pose_3d'])} samples to {args.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
