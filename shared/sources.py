"""2D sources: real images with 2D joint annotations, mapped to LSP-14, as the pool the matcher searches.

Reading a source is two separable steps:

1. ``shared.annotations.read_annotations`` parses an annotation file into an
   ``Annotations`` record (LSP-14 poses, visibility, resolved image paths)
   without decoding a single image; missing image files are dropped and
   counted there (the formats and ids are documented there).
2. ``load_pool`` filters the annotations (``shared.annotation_faults``),
   decodes the images once (``decode_images``, a thread pool over
   ``cv2.imread``) and builds the ``Pool``, mirrored by default.

Conventions (docs/design.md): poses are (.., 14, 2) float32 px in the image frame,
x right, y down; ``visible`` is False for occluded or unannotated joints. The
coordinates of an invisible joint are whatever the annotation file holds
(in LSPET 99% of them lie outside the image: there the flag mostly means "not
in the picture") or 0 when it holds NaN/inf: never use them without looking
at ``visible``. A mirrored entry's id appends ``"#m"``.
"""

from __future__ import annotations

import json
import logging
import os
import time
from collections.abc import Iterable, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from shared.annotation_faults import FILTER_RULES, annotation_faults
from shared.annotations import FORMATS, Annotations, read_annotations
from shared.errors import DataSourceError, EmptyPoolError, InvalidInputError
from shared.skeleton import flip_joints

log = logging.getLogger(__name__)

__all__ = ["FORMATS", "MIRROR_SUFFIX", "Pool", "base_id", "check_excluded", "decode_images", "load_pool",
           "mirror_pose", "mirror_visible", "pool_image", "read_id_list", "split_ids", "subset_pool"]

MIRROR_SUFFIX = "#m"

@dataclass
class Pool:
    """The annotated 2D pool Q that the matcher searches (Eq. 3).

    poses: (N, 14, 2) float32 px, in the frame of the entry's (possibly
        mirrored) image.
    visible: (N, 14) bool; False for occluded or unannotated joints.
    image_index: (N,) int, index into ``images``; a mirrored entry shares the
        decoded image of its original.
    mirrored: (N,) bool; True when the entry is the left/right mirror of its
        image (its pixels are ``images[image_index][:, ::-1]``).
    images: decoded BGR uint8 images (H, W, 3), one per distinct file.
    ids: (N,) entry ids such as ``"lspet/im00001"`` or ``"lspet/im00001#m"``.
    stats: counts reported by the loaders (found, skipped, filtered, ...).
    """

    poses: np.ndarray
    visible: np.ndarray
    image_index: np.ndarray
    mirrored: np.ndarray
    images: list[np.ndarray]
    ids: list[str]
    stats: dict[str, int] = field(default_factory=dict)

    def __len__(self) -> int:
        return len(self.ids)


# --- Pure array functions ------------------------------------------------------------


def mirror_pose(pose_2d: np.ndarray, width: float | np.ndarray) -> np.ndarray:
    """The pose in the left/right mirrored image.

    pose_2d: (..., 14, 2) px; width: image width in px, a scalar or an array
    broadcasting against (...). Returns (..., 14, 2) px: x -> width - 1 - x
    (pixel centres map onto pixel centres of ``image[:, ::-1]``), then the
    joints swap left and right names (``skeleton.flip_joints``). Mirroring
    twice gives the input back.
    """
    out = np.array(pose_2d, copy=True)
    out[..., 0] = np.asarray(width, out.dtype)[..., None] - 1 - out[..., 0]
    return flip_joints(out, axis=-2)


def mirror_visible(visible: np.ndarray) -> np.ndarray:
    """(..., 14) visibility of the mirrored pose (the left/right names swap)."""
    return flip_joints(visible, axis=-1)


# --- Images -------------------------------------------------------------------------------


def _read_image(path: Path) -> np.ndarray | None:
    # Annotations are in the stored pixel grid, so EXIF rotation must not apply.
    image = cv2.imread(str(path), cv2.IMREAD_COLOR | cv2.IMREAD_IGNORE_ORIENTATION)
    if image is None or image.shape[0] < 2 or image.shape[1] < 2:
        return None
    return image


def decode_images(paths: Sequence[str | os.PathLike], workers: int | None = None) -> list[np.ndarray | None]:
    """Decode image files to BGR uint8 (H, W, 3), in order; None where unreadable.

    ``cv2.imread`` releases the GIL, so a thread pool of ``workers`` threads
    (default: the CPU count, at most 16) decodes files in parallel.
    """
    workers = workers or min(16, os.cpu_count() or 1)
    if workers <= 1 or len(paths) < 2:
        return [_read_image(Path(p)) for p in paths]
    with ThreadPoolExecutor(workers) as ex:
        return list(ex.map(lambda p: _read_image(Path(p)), paths, chunksize=64))


# --- The pool ------------------------------------------------------------------------------


def base_id(entry_id: str) -> str:
    """The id of an entry's original (``"x#m"`` -> ``"x"``)."""
    return entry_id[:-len(MIRROR_SUFFIX)] if entry_id.endswith(MIRROR_SUFFIX) else entry_id


def _add(counts: dict[str, int], key: str, value: int) -> None:
    counts[key] = counts.get(key, 0) + int(value)


def _drop_faults(ann: Annotations, counts: dict[str, int], image_sizes: np.ndarray | None = None) -> Annotations:
    """The entries of ``ann`` without faults, counting each rule in ``counts``."""
    reasons = annotation_faults(ann.poses, ann.visible, image_sizes)
    for rule in FILTER_RULES:
        _add(counts, f"filtered_{rule}", np.sum(reasons == rule))
    return ann.select(reasons == "")


def _read_sources(sources: list[tuple[str, Path]], exclude: set[str], counts: dict[str, dict[str, int]]
                  ) -> list[Annotations]:
    """The annotations of each source, without the excluded ids and the entries with faults."""
    parts: list[Annotations] = []
    for fmt, path in sources:
        ann = read_annotations(fmt, path)
        c = counts.setdefault(ann.source, {})
        for key, value in ann.stats.items():
            _add(c, key, value)
        excluded = np.array([i in exclude for i in ann.ids], bool)
        _add(c, "excluded", excluded.sum())
        parts.append(_drop_faults(ann.select(~excluded), c))
    return parts


def _cap_images(parts: list[Annotations], max_images: int, counts: dict[str, dict[str, int]]) -> None:
    """Keep (in place) the entries of the first ``max_images`` distinct images, in source order."""
    chosen: set[Path] = set()
    for k, ann in enumerate(parts):
        for p in ann.image_paths:
            if len(chosen) < max_images:
                chosen.add(p)
        keep = np.array([p in chosen for p in ann.image_paths], bool)
        _add(counts[ann.source], "capped", (~keep).sum())
        parts[k] = ann.select(keep)


def _check_unique_ids(parts: list[Annotations]) -> None:
    all_ids = [i for ann in parts for i in ann.ids]
    if len(set(all_ids)) != len(all_ids):
        seen: set[str] = set()
        dupes = sorted({i for i in all_ids if i in seen or seen.add(i)})[:5]
        raise InvalidInputError(f"duplicate 2D entry ids across sources, e.g. {dupes}", ids=dupes)


def _decode_parts(parts: list[Annotations], counts: dict[str, dict[str, int]]
                  ) -> tuple[list[np.ndarray], dict[Path, int]]:
    """Decode each distinct image once; drop (in place) the entries whose image is unreadable or whose
    pose fails the image-size rules. Returns (the images kept, image path -> its index among them)."""
    distinct = list(dict.fromkeys(p for ann in parts for p in ann.image_paths))
    started = time.perf_counter()
    decoded = dict(zip(distinct, decode_images(distinct)))
    log.info("decoded %d images in %.1f s", len(distinct), time.perf_counter() - started)
    images: list[np.ndarray] = []
    slot: dict[Path, int] = {}
    for k, ann in enumerate(parts):
        c = counts[ann.source]
        _add(c, "images_unreadable", len({p for p in ann.image_paths if decoded[p] is None}))
        ann = ann.select(np.array([decoded[p] is not None for p in ann.image_paths], bool))
        sizes = np.array([decoded[p].shape[1::-1] for p in ann.image_paths], np.int64).reshape(-1, 2)
        ann = _drop_faults(ann, c, sizes)
        _add(c, "kept", len(ann))
        for p in ann.image_paths:
            if p not in slot:
                slot[p] = len(images)
                images.append(decoded[p])
        parts[k] = ann
    return images, slot


def _assemble(parts: list[Annotations], images: list[np.ndarray], slot: dict[Path, int], mirror: bool,
              stats: dict[str, int]) -> Pool:
    """The Pool of the kept entries, followed by their mirrors with ``mirror``."""
    ids = [i for ann in parts for i in ann.ids]
    if not ids:
        raise EmptyPoolError("no usable 2D entry in the given sources", stats=stats)
    poses = np.concatenate([ann.poses for ann in parts]).astype(np.float32)
    visible = np.concatenate([ann.visible for ann in parts])
    image_index = np.array([slot[p] for ann in parts for p in ann.image_paths], np.int64)
    # Invisible joints may hold NaN/inf in the file; keep the arithmetic finite.
    poses[~np.isfinite(poses)] = 0.0
    mirrored = np.zeros(len(ids), bool)
    if mirror:
        widths = np.array([im.shape[1] for im in images], np.float32)[image_index]
        poses = np.concatenate([poses, mirror_pose(poses, widths)])
        visible = np.concatenate([visible, mirror_visible(visible)])
        image_index = np.concatenate([image_index, image_index])
        mirrored = np.concatenate([mirrored, np.ones(len(ids), bool)])
        ids = ids + [i + MIRROR_SUFFIX for i in ids]
    stats["entries"] = len(ids)
    stats["images"] = len(images)
    return Pool(poses, visible, image_index, mirrored, images, ids, stats)


def load_pool(sources: list[tuple[str, Path]], mirror: bool = True, exclude_ids: set[str] | None = None,
              max_images: int | None = None) -> Pool:
    """Load 2D sources into one Pool, decoding each image once.

    sources: ``(format, path)`` pairs, format one of FORMATS (see module doc).
    mirror: append the left/right mirror of every entry (``ids`` + ``"#m"``,
        same ``image_index``, pose in the mirrored image frame); the mirrored
        block follows the originals, so entry i + N mirrors entry i.
    exclude_ids: base ids to leave out (a trailing ``"#m"`` is ignored), before
        mirroring, e.g. a held-out validation set.
    max_images: decode at most this many distinct images: the first ones, in
        source order, among the entries that pass the annotation-only filters.

    ``stats`` keys, per source (``"<source>/<key>"``), in the order of the
    steps: ``annotations``, ``images_found``, ``images_missing`` (reader),
    ``excluded``, ``filtered_<rule>`` for each of FILTER_RULES, ``capped``
    (entries beyond max_images), ``images_unreadable`` (found but not
    decodable; their entries are dropped), ``kept``; then the totals
    ``entries`` (after mirroring) and ``images``. The order is deterministic:
    sources in the given order, entries in file order. Raises EmptyPoolError
    when no entry survives and InvalidInputError when two entries share an id.
    """
    counts: dict[str, dict[str, int]] = {}
    parts = _read_sources(sources, {base_id(i) for i in (exclude_ids or ())}, counts)
    if max_images is not None:
        _cap_images(parts, max_images, counts)
    _check_unique_ids(parts)
    images, slot = _decode_parts(parts, counts)
    stats = {f"{source}/{key}": value for source, c in counts.items() for key, value in c.items()}
    return _assemble(parts, images, slot, mirror, stats)


def pool_image(pool: Pool, i: int) -> np.ndarray:
    """The (H, W, 3) BGR image of entry i, in the frame of its pose.

    A view, never a copy: a mirrored entry gets ``image[:, ::-1]`` (negative
    stride; call ``np.ascontiguousarray`` where a contiguous buffer is needed).
    """
    image = pool.images[int(pool.image_index[i])]
    return image[:, ::-1] if pool.mirrored[i] else image


def subset_pool(pool: Pool, indices: Sequence[int] | np.ndarray) -> Pool:
    """The entries at ``indices`` (in that order) as a new Pool.

    Only the images those entries use are kept (shared, not copied), and
    ``image_index`` is renumbered; stats are copied.
    """
    idx = np.asarray(indices, np.int64).reshape(-1)
    used, image_index = np.unique(pool.image_index[idx], return_inverse=True)
    return Pool(pool.poses[idx], pool.visible[idx], image_index.astype(np.int64), pool.mirrored[idx],
                [pool.images[k] for k in used], [pool.ids[k] for k in idx], dict(pool.stats))


def split_ids(ids: Iterable[str], n: int, seed: int = 0) -> tuple[list[str], list[str]]:
    """Pick a seeded, deterministic held-out set of about n base ids.

    ids: entry ids (e.g. ``pool.ids`` or ``Annotations.ids``); ``"#m"`` is
    stripped and duplicates merge. Entries of one image (the id up to its
    first ``"#"``, e.g. COCO persons) go to the same side, so no image's pixels
    leak from the held-out set into the pool. Whole images are drawn in a
    seeded random order until at least n ids are held out (exactly n when each
    image holds one person). Returns (held_out, rest), each sorted.
    """
    bases = sorted({base_id(i) for i in ids})
    if not 0 <= n <= len(bases):
        raise InvalidInputError(f"cannot hold out {n} of {len(bases)} ids", n=n, available=len(bases))
    groups: dict[str, list[str]] = {}
    for b in bases:
        groups.setdefault(b.split("#", 1)[0], []).append(b)
    keys = sorted(groups)
    order = np.random.default_rng(seed).permutation(len(keys))
    held: list[str] = []
    for k in order:
        if len(held) >= n:
            break
        held.extend(groups[keys[k]])
    held_set = set(held)
    return sorted(held), [b for b in bases if b not in held_set]


def read_id_list(path: str | os.PathLike) -> set[str]:
    """Ids from a JSON file: a list of strings, or an object with an ``ids`` list."""
    try:
        data = json.loads(Path(path).read_text())
    except (OSError, ValueError) as e:
        raise DataSourceError(str(path), f"unreadable id list: {e}") from e
    ids = data.get("ids") if isinstance(data, dict) else data
    if not isinstance(ids, list) or not all(isinstance(i, str) for i in ids):
        raise DataSourceError(str(path), "expected a JSON list of id strings or {\"ids\": [...]}")
    return set(ids)


def load_pool_of(sources: Sequence[tuple[str, Path]], include_ids: set[str], mirror: bool = True) -> Pool:
    """The 2D pool of the entries of ``sources`` whose base id is in ``include_ids`` (and their mirrors).

    The other entries are excluded before any image is decoded (``load_pool``'s
    ``exclude_ids``). Raises InvalidInputError when none of the ids is in the
    sources, or when the pool would hold any other entry.
    """
    others: set[str] = set()
    for fmt, path in sources:
        others.update(i for i in read_annotations(fmt, path).ids if i not in include_ids)
    pool = load_pool(list(sources), mirror=mirror, exclude_ids=others)
    stray = {base_id(i) for i in pool.ids} - include_ids
    if stray:
        raise InvalidInputError(f"{len(stray)} pool entries are not among the included ids, e.g. "
                                f"{sorted(stray)[:3]}", count=len(stray))
    return pool


def check_excluded(pool: Pool, exclude_ids: set[str] | None) -> None:
    """Prove that none of ``exclude_ids`` (e.g. held-out validation photos) is in the pool.

    Raises InvalidInputError naming a few of those that are (by base id, so a
    mirrored entry counts too).
    """
    leaked = (exclude_ids or set()) & {base_id(i) for i in pool.ids}
    if leaked:
        raise InvalidInputError(f"{len(leaked)} excluded ids are in the pool, e.g. {sorted(leaked)[:3]}",
                                count=len(leaked))
