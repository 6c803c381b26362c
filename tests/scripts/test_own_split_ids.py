"""The own-split id list of a real lifted shard folder, against the split rule applied key by key."""

from __future__ import annotations

import hashlib

import numpy as np
import pytest

from scripts.own_split_ids import main, own_split_ids
from shared.shards import ShardWriter, encode_jpeg, sample_label
from shared.sources import read_id_list
from shared.synthesis import sample_key


def write_lifted(folder, count: int, per_shard: int) -> list[tuple[str, str, int]]:
    """Shards of ``count`` lifted-like samples; returns (key, source id, visible joints) per sample."""
    rows, image = [], encode_jpeg(np.zeros((8, 8, 3), np.uint8))
    for first in range(0, count, per_shard):
        with ShardWriter(folder / f"shard-{first // per_shard:05d}.tar") as writer:
            for n in range(first, min(first + per_shard, count)):
                visible = np.arange(14) < 7 + n % 8  # 7 to 14 visible joints
                writer.write(sample_key(n), image, sample_label(np.zeros((14, 2)), np.zeros((14, 3)), visible,
                                                                source_ids=[f"lspet/im{n:05d}"]))
                rows.append((sample_key(n), f"lspet/im{n:05d}", int(visible.sum())))
    return rows


def test_ids_are_the_val_keys_with_enough_visible_joints(tmp_path):
    rows = write_lifted(tmp_path, 60, 25)
    # The rule by hand: a key's blake2b-64 over "key:KEY", as a fraction of 2**64, under the val fraction.
    fraction = {key: int.from_bytes(hashlib.blake2b(f"key:{key}".encode(), digest_size=8).digest(), "big") / 2.0 ** 64
                for key, _, _ in rows}
    expected = sorted(i for key, i, seen in rows if fraction[key] < 0.3 and seen >= 10)
    assert 0 < len(expected) < 60
    assert own_split_ids(tmp_path, 0.3, 10) == expected
    assert own_split_ids(tmp_path, 0.3, 0) == sorted(i for key, i, _ in rows if fraction[key] < 0.3)

    out = tmp_path / "ids.json"
    main([str(tmp_path), "--out", str(out), "--val-fraction", "0.3"])
    assert read_id_list(out) == set(expected)


def test_an_empty_split_is_an_error_not_an_empty_list(tmp_path):
    write_lifted(tmp_path, 10, 10)
    out = tmp_path / "ids.json"
    with pytest.raises(SystemExit, match="no lifted sample"):
        main([str(tmp_path), "--out", str(out), "--val-fraction", "0.0"])
    assert not out.exists()
