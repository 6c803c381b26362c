"""The held-out-subject shard on a tiny H3.6M-format subject and the in-repo photo fixture."""

from __future__ import annotations

import json

import numpy as np
import pytest

from services.synth.heldout import main
from shared.sources import load_pool_of
from shared.camera import Camera, project_points
from shared.shards import decode_jpeg, iter_shard, list_shards, sha256_file
from shared.sources import base_id
from tests.services.synth.heldout_support import INCLUDED_IDS, LSP_FIXTURE, SEQUENCES, build_tiny_heldout


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    return build_tiny_heldout(tmp_path_factory.mktemp("heldout"))


def test_the_shard_shows_each_pose_of_the_subject_once_from_the_included_photos_only(tiny):
    samples = [s for shard in list_shards(tiny["shard"]) for s in iter_shard(shard)]
    assert [key for key, _, _ in samples] == ["000000000", "000000001", "000000002"]
    assert sorted(label["mocap"]["id"] for _, _, label in samples) == sorted(f"h36m/S9/{k}" for k in SEQUENCES)
    for _, jpeg, label in samples:
        assert decode_jpeg(jpeg).shape == (220, 220, 3)
        assert {base_id(i) for i in label["source_ids"]} <= set(INCLUDED_IDS)
        pose_2d = project_points(np.array(label["pose_3d"]), Camera.from_dict(label["camera"]))
        assert abs(pose_2d - np.array(label["pose_2d"])).max() < 0.01
    counts = json.loads((tiny["shard"] / "manifest.json").read_text())["counts"]
    assert counts["library_poses"] == 3 and counts["images"] == 3 and counts["views_per_pose"] == 1
    assert counts["included_ids"] == counts["included_ids_in_pool"] == len(INCLUDED_IDS)
    assert counts["pool_entries"] == 2 * counts["included_ids_in_pool"]  # each photo and its mirror


def test_the_same_command_gives_the_same_shards(tiny, tmp_path):
    again = build_tiny_heldout(tmp_path)
    assert [sha256_file(p) for p in list_shards(again["shard"])] == [sha256_file(p) for p in list_shards(tiny["shard"])]


def test_the_pool_holds_the_included_photos_and_nothing_else():
    pool = load_pool_of([("lsp", LSP_FIXTURE)], {"lsp/im00002", "lsp/im00005"})
    assert {base_id(i) for i in pool.ids} <= {"lsp/im00002", "lsp/im00005"} and len(pool.ids) > 0
    assert pool.stats["lsp/excluded"] == 6


def test_more_poses_than_the_subject_has_is_a_clear_error(tiny, tmp_path, capsys):
    code = main(["--mocap", f"h36m:{tiny['subject']}", "--images", f"lsp:{LSP_FIXTURE}", "--include-ids",
                 str(tiny["ids"]), "--num-poses", "4", "--out", str(tmp_path / "out")])
    assert code == 2 and "3 distinct poses" in capsys.readouterr().err


def test_an_id_list_that_names_no_photo_of_the_sources_is_refused(tmp_path, tiny, capsys):
    ids = tmp_path / "ids.json"
    ids.write_text(json.dumps(["coco/000001"]))
    code = main(["--mocap", f"h36m:{tiny['subject']}", "--images", f"lsp:{LSP_FIXTURE}", "--include-ids", str(ids),
                 "--num-poses", "1", "--out", str(tmp_path / "out")])
    assert code == 2 and "no usable 2D entry" in capsys.readouterr().err
