"""WebDataset-compatible shards: tar files of ``{key}.jpg`` + ``{key}.json``.

A shard is written under a temporary name in the same folder and renamed when
complete, so a reader never sees half a shard under a shard name. The tar
bytes depend only on the samples (fixed mtime, owner and mode), so the same
samples always give a byte-identical shard.
"""

from __future__ import annotations

import hashlib
import io
import json
import os
import tarfile
from collections import Counter
from collections.abc import Iterator
from functools import lru_cache
from importlib import metadata
from pathlib import Path

import cv2
import numpy as np

import shared
from shared.errors import DataSourceError, InvalidInputError

JPEG_QUALITY = 92
SHARD_SUFFIX = ".tar"
TMP_MARK = ".tmp-"


def shard_name(chunk: int) -> str:
    """The file name of a job's shard number ``chunk``."""
    return f"shard-{chunk:05d}{SHARD_SUFFIX}"


def chunk_range(chunk: int, shard_size: int, total: int) -> tuple[int, int]:
    """Image numbers [start, stop) of a chunk: one shard of ``shard_size`` images out of ``total``."""
    start = chunk * shard_size
    return start, min(start + shard_size, total)


@lru_cache(maxsize=1)
def code_version() -> str:
    """The installed ``mocap-synth`` distribution's version (package metadata).

    ``shared.__version__`` when the code runs from a tree that is not installed;
    the two agree, since pyproject.toml takes its version from ``shared.__version__``.
    """
    try:
        return metadata.version("mocap-synth")
    except metadata.PackageNotFoundError:
        return shared.__version__


def sample_label(pose_2d: np.ndarray, pose_3d: np.ndarray, visibility: np.ndarray, **fields: object) -> dict:
    """The JSON label stored next to a sample's image (docs/design.md), with ``fields`` after the poses.

    pose_2d: (14, 2) px, kept to 1e-4 px; pose_3d: (14, 3) mm, kept to 1e-3 mm;
    visibility: (14,) flags, stored as 0/1.
    """
    return {"pose_2d": np.round(np.asarray(pose_2d, float), 4).tolist(),
            "pose_3d": np.round(np.asarray(pose_3d, float), 3).tolist(),
            "visibility": [int(v) for v in visibility], **fields}


def encode_jpeg(image: np.ndarray, quality: int = JPEG_QUALITY) -> bytes:
    """Encode an (H, W, 3) uint8 BGR image as JPEG bytes."""
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError("JPEG encoding failed")
    return buf.tobytes()


def decode_jpeg(data: bytes) -> np.ndarray:
    """Decode JPEG (or PNG) bytes to an (H, W, 3) uint8 BGR image."""
    image = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_COLOR)
    if image is None:
        raise ValueError("undecodable image bytes")
    return image


class ShardWriter:
    """Write one shard atomically.

    >>> with ShardWriter(Path("out/shard-00000.tar")) as w:
    ...     w.write("000000", jpeg_bytes, label_dict)

    On a clean exit the temporary file is renamed to the shard name; on an
    exception it is removed and no shard appears.
    """

    def __init__(self, path: str | os.PathLike) -> None:
        self.path = Path(path)
        self.tmp_path = self.path.with_name(f"{self.path.name}{TMP_MARK}{os.getpid()}")
        self.count = 0
        self._keys: set[str] = set()
        self._tar: tarfile.TarFile | None = None

    def __enter__(self) -> "ShardWriter":
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._tar = tarfile.open(self.tmp_path, "w", format=tarfile.USTAR_FORMAT)
        return self

    def write(self, key: str, jpeg: bytes, label: dict) -> None:
        if "." in key or "/" in key or key in self._keys:
            raise ValueError(f"invalid or repeated sample key {key!r}")
        self._keys.add(key)
        self._add(f"{key}.jpg", jpeg)
        self._add(f"{key}.json", json.dumps(label, sort_keys=True, separators=(",", ":")).encode())
        self.count += 1

    def _add(self, name: str, data: bytes) -> None:
        info = tarfile.TarInfo(name)
        info.size, info.mtime, info.mode = len(data), 0, 0o644
        info.uid = info.gid = 0
        info.uname = info.gname = ""
        self._tar.addfile(info, io.BytesIO(data))

    def __exit__(self, exc_type, exc, tb) -> None:
        self._tar.close()
        if exc_type is None:
            with open(self.tmp_path, "rb+") as f:
                os.fsync(f.fileno())
            os.replace(self.tmp_path, self.path)
        else:
            self.tmp_path.unlink(missing_ok=True)


def iter_shard(path: str | os.PathLike, errors: Counter | None = None) -> Iterator[tuple[str, bytes, dict]]:
    """Yield (key, jpeg_bytes, label) for each complete sample of a shard.

    A sample whose JPEG or JSON is missing or whose JSON does not parse is
    skipped and counted in ``errors["bad_sample"]``; an unreadable or truncated
    tar is counted in ``errors["bad_shard"]`` and stops that shard only.
    Without an ``errors`` counter, problems raise DataSourceError.
    """
    pending: dict[str, dict[str, bytes]] = {}
    try:
        with tarfile.open(path, "r") as tar:
            for member in tar:
                if not member.isfile():
                    continue
                key, _, ext = member.name.rpartition(".")
                data = tar.extractfile(member).read()
                parts = pending.setdefault(key, {})
                parts[ext] = data
                if "jpg" in parts and "json" in parts:
                    del pending[key]
                    try:
                        label = json.loads(parts["json"])
                    except ValueError as e:
                        if errors is None:
                            raise DataSourceError(str(path), f"sample {key}: bad JSON") from e
                        errors["bad_sample"] += 1
                        continue
                    yield key, parts["jpg"], label
    except (tarfile.TarError, OSError, EOFError) as e:
        if errors is None:
            raise DataSourceError(str(path), f"unreadable shard: {e}") from e
        errors["bad_shard"] += 1
    if pending:
        if errors is None:
            raise DataSourceError(str(path), f"{len(pending)} incomplete samples")
        errors["bad_sample"] += len(pending)


def list_shards(folder: str | os.PathLike) -> list[Path]:
    """The complete shards of a folder, sorted by name (temporary files excluded)."""
    return sorted(p for p in Path(folder).glob(f"*{SHARD_SUFFIX}") if TMP_MARK not in p.name)


def sha256_file(path: str | os.PathLike) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def write_text_atomic(path: str | os.PathLike, text: str) -> None:
    """Write ``text`` to a temporary file and rename it over ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f"{path.name}{TMP_MARK}{os.getpid()}")
    tmp.write_text(text)
    os.replace(tmp, path)


def write_json_atomic(path: str | os.PathLike, obj: object) -> None:
    """Write JSON to a temporary file and rename it over ``path``."""
    write_text_atomic(path, json.dumps(obj, indent=2, sort_keys=True))


def write_manifest(folder: str | os.PathLike, spec: dict, counts: dict, shards: list[Path],
                   code_version: str) -> dict:
    """Write ``folder/manifest.json``: spec, counts, shard list with sha256, version."""
    manifest = {
        "spec": spec,
        "counts": counts,
        "shards": [{"name": Path(s).name, "sha256": sha256_file(s)} for s in shards],
        "code_version": code_version,
    }
    write_json_atomic(Path(folder) / "manifest.json", manifest)
    return manifest


def finished_manifest(folder: str | os.PathLike, spec: dict) -> dict | None:
    """``folder/manifest.json`` when it records ``spec`` and every shard it lists is there, else None:
    the job that spec describes is finished in ``folder`` and need not run again."""
    path = Path(folder) / "manifest.json"
    if not path.exists():
        return None
    manifest = json.loads(path.read_text())
    if manifest.get("spec") != spec or not all((Path(folder) / s["name"]).exists() for s in manifest["shards"]):
        return None
    return manifest


def claim_output(out: str | os.PathLike, spec: dict) -> None:
    """Record the spec in OUT/spec.json; refuse to mix two different jobs in one folder.

    Shards are deterministic given the spec, so a folder holding the shards of
    the same spec can be resumed: complete shards are kept, not rewritten.
    """
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    path = out / "spec.json"
    if path.exists():
        if json.loads(path.read_text()) != spec:
            raise InvalidInputError(f"{out} holds the shards of another spec ({path}); use a new --out")
    else:
        write_json_atomic(path, spec)
