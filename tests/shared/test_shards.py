import json
import tarfile
from collections import Counter

import numpy as np
import pytest

from shared import shards
from shared.errors import DataSourceError


def _write(path, n=3, seed=0):
    rng = np.random.default_rng(seed)
    with shards.ShardWriter(path) as w:
        for i in range(n):
            img = rng.integers(0, 255, (220, 220, 3), dtype=np.uint8)
            w.write(f"{i:06d}", shards.encode_jpeg(img), {"i": i, "pose_2d": [[1.5, 2.0]] * 14})
    return w


def test_round_trip(tmp_path):
    p = tmp_path / "shard-00000.tar"
    w = _write(p)
    assert w.count == 3 and p.exists()
    got = list(shards.iter_shard(p))
    assert [k for k, _, _ in got] == ["000000", "000001", "000002"]
    assert shards.decode_jpeg(got[1][1]).shape == (220, 220, 3)
    assert got[2][2]["i"] == 2
    # WebDataset layout: {key}.jpg then {key}.json.
    with tarfile.open(p) as t:
        assert t.getnames()[:2] == ["000000.jpg", "000000.json"]


def test_byte_identical_rewrite(tmp_path):
    a, b = tmp_path / "a.tar", tmp_path / "b.tar"
    _write(a)
    _write(b)
    assert a.read_bytes() == b.read_bytes()


def test_atomic_no_shard_on_error(tmp_path):
    p = tmp_path / "shard-00001.tar"
    with pytest.raises(RuntimeError):
        with shards.ShardWriter(p) as w:
            w.write("x", b"jpg", {})
            assert not p.exists()  # only the temporary name exists while writing
            raise RuntimeError("boom")
    assert not p.exists() and list(tmp_path.iterdir()) == []


def test_list_shards_ignores_temporaries(tmp_path):
    _write(tmp_path / "shard-00000.tar")
    (tmp_path / "shard-00001.tar.tmp-123").write_bytes(b"partial")
    assert [p.name for p in shards.list_shards(tmp_path)] == ["shard-00000.tar"]


def test_repeated_key_rejected(tmp_path):
    with pytest.raises(ValueError):
        with shards.ShardWriter(tmp_path / "s.tar") as w:
            w.write("a", b"1", {})
            w.write("a", b"2", {})


def test_corrupt_shard_is_counted_or_raises(tmp_path):
    p = tmp_path / "bad.tar"
    _write(p, n=4)
    p.write_bytes(p.read_bytes()[:3000])  # truncated inside the first JPEG
    errors = Counter()
    assert list(shards.iter_shard(p, errors)) == []
    assert errors["bad_shard"] + errors["bad_sample"] >= 1
    with pytest.raises(DataSourceError):
        list(shards.iter_shard(p))


def test_bad_json_sample_skipped(tmp_path):
    p = tmp_path / "s.tar"
    with shards.ShardWriter(p) as w:
        w.write("good", b"jpg", {"a": 1})
        w._add("bad.jpg", b"jpg")
        w._add("bad.json", b"{not json")
    errors = Counter()
    assert [k for k, _, _ in shards.iter_shard(p, errors)] == ["good"]
    assert errors["bad_sample"] == 1


def test_manifest(tmp_path):
    p = tmp_path / "shard-00000.tar"
    _write(p)
    m = shards.write_manifest(tmp_path, {"seed": 1}, {"images": 3}, [p], "0.1.0")
    on_disk = json.loads((tmp_path / "manifest.json").read_text())
    assert on_disk == m and m["shards"][0]["sha256"] == shards.sha256_file(p)
    assert len(m["shards"][0]["sha256"]) == 64


def test_finished_manifest_only_for_the_same_spec_with_every_shard_there(tmp_path):
    p = tmp_path / "shard-00000.tar"
    assert shards.finished_manifest(tmp_path, {"seed": 1}) is None  # nothing written yet
    _write(p)
    m = shards.write_manifest(tmp_path, {"seed": 1}, {"images": 3}, [p], "0.1.0")
    assert shards.finished_manifest(tmp_path, {"seed": 1}) == m
    assert shards.finished_manifest(tmp_path, {"seed": 2}) is None
    p.unlink()
    assert shards.finished_manifest(tmp_path, {"seed": 1}) is None


@pytest.mark.parametrize("chunk,expected", [(0, (0, 8)), (1, (8, 16)), (2, (16, 20))])
def test_chunk_range_covers_one_shard(chunk, expected):
    assert shards.chunk_range(chunk, shard_size=8, total=20) == expected


def test_shard_name_sorts_by_chunk():
    assert shards.shard_name(7) == "shard-00007.tar"
    assert sorted([shards.shard_name(10), shards.shard_name(9)]) == [shards.shard_name(9), shards.shard_name(10)]


def test_sample_label_rounds_the_poses_and_keeps_fields_after_them():
    from shared.shards import sample_label

    pose_2d = np.full((14, 2), 1.234567)
    pose_3d = np.full((14, 3), -9.87654)
    label = sample_label(pose_2d, pose_3d, np.array([True] * 13 + [False]), source_ids=["a"], mocap={"id": "m"})
    assert list(label) == ["pose_2d", "pose_3d", "visibility", "source_ids", "mocap"]
    assert label["pose_2d"][0] == [1.2346, 1.2346] and label["pose_3d"][13] == [-9.877, -9.877, -9.877]
    assert label["visibility"] == [1] * 13 + [0]
