"""The local CLI end to end on the tiny in-repo fixture (no Redis)."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from services.synth.local import main, sheet_numbers
from shared.camera import Camera, project_points
from shared.shards import decode_jpeg, iter_shard, list_shards, sha256_file
from tests.support import FIXTURES

FIXTURE = FIXTURES / "synth"


def run_cli(out, *extra: str) -> int:
    return main(["--mocap", f"bvh:{FIXTURE / 'mocap'}", "--images", f"lsp:{FIXTURE / 'lsp'}",
                 "--num-poses", "3", "--views-per-pose", "3", "--seed", "5", "--shard-size", "4",
                 "--out", str(out), *extra])


def test_local_cli_writes_shards_manifest_and_contact_sheet(tmp_path):
    sheet = tmp_path / "sheet.png"
    assert run_cli(tmp_path / "out", "--contact-sheet", str(sheet)) == 0
    shards = list_shards(tmp_path / "out")
    assert [s.name for s in shards] == ["shard-00000.tar", "shard-00001.tar", "shard-00002.tar"]
    samples = [s for path in shards for s in iter_shard(path)]
    assert [key for key, _, _ in samples] == [f"{n:09d}" for n in range(9)]
    for _, jpeg, label in samples:
        assert decode_jpeg(jpeg).shape == (220, 220, 3)
        pose_2d = project_points(np.array(label["pose_3d"]), Camera.from_dict(label["camera"]))
        assert abs(pose_2d - np.array(label["pose_2d"])).max() < 0.01
        assert len(label["source_ids"]) == 14 and label["mocap"]["id"].startswith("mocap/")
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["counts"]["images"] == 9 and manifest["counts"]["shards"] == 3
    assert [s["sha256"] for s in manifest["shards"]] == [sha256_file(s) for s in shards]
    picture = cv2.imread(str(sheet))
    assert picture is not None and picture.shape[1] > 3 * 220  # 9 images: a 4-column sheet


def test_local_cli_is_deterministic(tmp_path):
    assert run_cli(tmp_path / "a") == 0 and run_cli(tmp_path / "b") == 0
    a, b = list_shards(tmp_path / "a"), list_shards(tmp_path / "b")
    assert [sha256_file(p) for p in a] == [sha256_file(p) for p in b]
    assert (tmp_path / "a" / "contact_sheet.png").is_file()


def test_local_cli_reports_a_missing_source(tmp_path, capsys):
    code = main(["--mocap", f"bvh:{tmp_path / 'nowhere'}", "--images", f"lsp:{FIXTURE / 'lsp'}",
                 "--num-poses", "1", "--views-per-pose", "1", "--out", str(tmp_path / "out")])
    assert code == 2 and "nowhere" in capsys.readouterr().err


def test_local_cli_rejects_bad_arguments(tmp_path):
    with pytest.raises(SystemExit):
        main(["--mocap", "no-format", "--images", f"lsp:{FIXTURE / 'lsp'}", "--num-poses", "1",
              "--out", str(tmp_path)])
    with pytest.raises(SystemExit):
        run_cli(tmp_path, "--shard-size", "0")


def test_sheet_numbers_spread_over_the_job():
    assert sheet_numbers(5) == set(range(5))
    assert sheet_numbers(160) == set(range(0, 160, 10))


def test_local_cli_two_workers_give_the_same_shards(tmp_path):
    assert run_cli(tmp_path / "one") == 0 and run_cli(tmp_path / "two", "--workers", "2") == 0
    one, two = list_shards(tmp_path / "one"), list_shards(tmp_path / "two")
    assert [p.name for p in one] == [p.name for p in two]
    assert [sha256_file(p) for p in one] == [sha256_file(p) for p in two]


def test_local_cli_resumes_and_keeps_complete_shards(tmp_path):
    out = tmp_path / "out"
    assert run_cli(out) == 0
    shards = list_shards(out)
    digests = [sha256_file(p) for p in shards]
    shards[1].unlink()  # as if the run had been killed before this shard was renamed
    kept = shards[0].stat().st_mtime_ns
    assert run_cli(out) == 0
    assert [sha256_file(p) for p in list_shards(out)] == digests
    assert shards[0].stat().st_mtime_ns == kept  # not rewritten


def test_local_cli_refuses_to_mix_specs_in_one_folder(tmp_path, capsys):
    out = tmp_path / "out"
    assert run_cli(out) == 0
    assert run_cli(out, "--views-per-pose", "2") == 2
    assert "another spec" in capsys.readouterr().err


def test_local_cli_excludes_ids_from_the_pool(tmp_path):
    ids = tmp_path / "val.json"
    ids.write_text(json.dumps({"ids": ["lsp/im00001", "lsp/im00002"]}))
    assert run_cli(tmp_path / "out", "--exclude-ids", str(ids)) == 0
    used = {s.split("#")[0] for path in list_shards(tmp_path / "out") for _, _, label in iter_shard(path)
            for s in label["source_ids"]}
    assert used and not used & {"lsp/im00001", "lsp/im00002"}
    manifest = json.loads((tmp_path / "out" / "manifest.json").read_text())
    assert manifest["spec"]["exclude_ids"] == str(ids)


def test_local_cli_writes_the_mosaic_sheet(tmp_path):
    sheet = tmp_path / "docs" / "mosaic.png"
    assert run_cli(tmp_path / "out", "--mosaic-sheet", str(sheet)) == 0
    picture = cv2.imread(str(sheet))
    assert picture is not None and picture.shape[1] > 3 * 220  # (mosaic, blended) pairs, 4 tiles a row
