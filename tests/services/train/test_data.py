import numpy as np
import pytest

from scripts.toydata import POSE_NAMES, base_poses, make_sample, write_toy_shards
from services.train import data
from services.train.augment import (DISGUISE_GAIN, DISGUISE_OFFSET, NO_AUGMENT, Augment, augment_sample,
                                    disguise_photo, draw_rolls, erase_rectangle, mirror_sample, roll_sample,
                                    zoom_sample)
from services.train.labels import read_labels, split_fraction
from shared.camera import view_pose
from shared.clustering import PoseClasses
from shared.errors import DataSourceError
from shared.shards import ShardWriter, encode_jpeg, list_shards
from shared.skeleton import JOINT_INDEX


def _ids(stream, **loader):
    return [i for batch in data.make_loader(stream, drop_last=False, **loader) for i in batch["id"]]


def test_missing_or_empty_shard_directory_is_a_clear_error(tmp_path):
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "shard-00000.tar.tmp-1").write_bytes(b"half written")
    with pytest.raises(DataSourceError, match="holds no"):
        data.resolve_shards([tmp_path / "empty"])
    with pytest.raises(DataSourceError, match="does not exist"):
        data.resolve_shards([tmp_path / "absent"])
    with pytest.raises(DataSourceError, match="no shard directory"):
        data.resolve_shards([])


def test_several_directories_are_read_in_order(toy_shards, tmp_path):
    other = write_toy_shards(tmp_path / "more", 4, 1, seed=5)
    assert data.resolve_shards([toy_shards, tmp_path / "more"]) == list_shards(toy_shards) + other


def test_same_named_shards_of_two_folders_keep_distinct_ids(tmp_path):
    first = write_toy_shards(tmp_path / "shards", 4, 1, seed=5)
    second = write_toy_shards(tmp_path / "lifted", 4, 1, seed=5)
    assert [p.name for p in first] == [p.name for p in second]  # the same keys in same-named shards
    shards = data.resolve_shards([tmp_path / "shards", tmp_path / "lifted"])
    labels = read_labels(shards, split="all")
    streamed = _ids(data.ShardStream(shards, split="all"), batch_size=4, num_workers=0)
    assert sorted(streamed) == sorted(labels.ids)
    assert len(set(labels.ids)) == len(labels.ids) == 2 * len(read_labels(first, split="all").ids)
    assert {i.split("/")[0] for i in labels.ids} == {"shards", "lifted"}


def test_corrupt_shards_and_samples_are_skipped_and_counted(tmp_path):
    rng = np.random.default_rng(0)
    good = [make_sample(rng, i % 4, i) for i in range(3)]
    with ShardWriter(tmp_path / "shard-00000.tar") as w:
        for i, s in enumerate(good):
            w.write(f"good{i}", encode_jpeg(s.image), s.label())
        w.write("badjpeg", b"not a jpeg", good[0].label())
        w.write("badlabel", encode_jpeg(good[0].image), {**good[0].label(), "pose_2d": [[0, 0]] * 13})
    (tmp_path / "shard-00001.tar").write_bytes(b"this is no tar file" * 100)
    stream = data.ShardStream(data.resolve_shards([tmp_path]), split="all")
    assert _ids(stream, batch_size=2, num_workers=0) == [f"{tmp_path.name}/shard-00000/good{i}" for i in range(3)]
    assert stream.error_counts() == {"bad_shard": 1, "bad_sample": 0, "bad_image": 1, "bad_label": 1}


def test_a_truncated_shard_does_not_stop_the_stream(toy_shards, tmp_path):
    shards = list_shards(toy_shards)
    blob = shards[0].read_bytes()
    (tmp_path / "shard-00000.tar").write_bytes(blob[: len(blob) // 2])
    (tmp_path / "shard-00001.tar").write_bytes(shards[1].read_bytes())
    stream = data.ShardStream(data.resolve_shards([tmp_path]), split="all")
    ids = _ids(stream, batch_size=8, num_workers=0)
    assert sum(i.startswith(f"{tmp_path.name}/shard-00001/") for i in ids) == 24  # the whole good shard
    assert 0 < sum(i.startswith(f"{tmp_path.name}/shard-00000/") for i in ids) < 24
    errors = stream.error_counts()
    assert errors["bad_shard"] + errors["bad_sample"] >= 1


def test_train_and_val_split_the_mocap_poses(toy_shards):
    shards = data.resolve_shards([toy_shards])
    train = read_labels(shards, "train", 0.25).ids
    val = read_labels(shards, "val", 0.25).ids
    assert not set(train) & set(val) and len(train) + len(val) == 96 and 10 < len(val) < 40
    # The split follows the MoCap pose, not the view or the key.
    label = {"mocap": {"id": "cmu/02_01", "frame": 7}}
    assert split_fraction(label, "a") == split_fraction(dict(label, camera={}), "b")


@pytest.mark.parametrize("num_shards", [4, 1])
def test_workers_share_the_samples_exactly_once(toy_shards, tmp_path, num_shards):
    shards = data.resolve_shards([toy_shards])
    if num_shards == 1:  # fewer shards than workers: the workers split samples instead
        shards = shards[:1]
    want = _ids(data.ShardStream(shards, split="all"), batch_size=4, num_workers=0)
    got = _ids(data.ShardStream(shards, split="all", shuffle_buffer=8, seed=3), batch_size=4, num_workers=2)
    assert sorted(got) == sorted(want) and len(got) == len(set(got))
    two_ranks = [_ids(data.ShardStream(shards, split="all", rank=r, world_size=2), batch_size=4, num_workers=0)
                 for r in range(2)]
    assert sorted(two_ranks[0] + two_ranks[1]) == sorted(want) and not set(two_ranks[0]) & set(two_ranks[1])


@pytest.mark.parametrize("num_workers", [0, 2])
def test_skipping_batches_resumes_the_same_stream(toy_shards, num_workers):
    shards = data.resolve_shards([toy_shards])

    def batches(skip):
        stream = data.ShardStream(shards, "train", 0.2, augment=Augment(), shuffle_buffer=16, seed=1)
        stream.set_epoch(2, skip, 4)
        return [(b["id"], b["image"].sum().item()) for b in
                data.make_loader(stream, 4, num_workers, drop_last=True)]

    full = batches(0)
    assert batches(3) == full[3:]


def test_interleave_yields_every_item_once_in_stream_order():
    def stream(name, n):
        yield from (f"{name}{i}" for i in range(n))

    streams = ((w, stream(name, n)) for name, w, n in (("a", 1.0, 30), ("b", 3.0, 90), ("c", 1.0, 5)))
    out = list(data.interleave(streams, np.random.default_rng(0), cycle=2))
    assert sorted(out) == sorted([f"a{i}" for i in range(30)] + [f"b{i}" for i in range(90)] + ["c0", "c1", "c2",
                                                                                               "c3", "c4"])
    for name, n in (("a", 30), ("b", 90), ("c", 5)):
        assert [x for x in out if x[0] == name] == [f"{name}{i}" for i in range(n)]
    # Two open at once: "c" opens only when "a" or "b" has run out; "a" and "b" are mixed from the start.
    before_c = set(out[:out.index("c0")])
    assert "a29" in before_c or "b89" in before_c
    assert {x[0] for x in out[:10]} == {"a", "b"}
    # Weights 1:3 with sizes 30:90: both run out at about the same time.
    assert out.index("a29") > 90


def test_interleave_one_at_a_time_is_the_concatenation():
    streams = [(1.0, iter(range(3))), (5.0, iter(range(3, 5)))]
    assert list(data.interleave(streams, np.random.default_rng(0), cycle=1)) == [0, 1, 2, 3, 4]


def test_a_shuffling_stream_mixes_its_sources_in_every_batch(tmp_path):
    # Two sources of 48 samples, each in shards of 12: read one shard after the other with a small shuffle
    # buffer, every batch would come from one source.
    folders = [tmp_path / "a", tmp_path / "b"]
    write_toy_shards(folders[0], 48, num_shards=4)
    for i, path in enumerate(write_toy_shards(folders[1], 48, num_shards=4, seed=1)):
        path.rename(path.with_name(f"shard-{10 + i:05d}.tar"))  # sample ids name the shard: keep them apart
    shards = data.resolve_shards(folders)
    sources = {sid: src for src, f in zip("ab", folders) for sid in read_labels(data.resolve_shards([f])).ids}
    assert len(sources) == 96
    stream = data.ShardStream(shards, split="all", shuffle_buffer=4, seed=0)
    batches = [{sources[i] for i in b["id"]} for b in data.make_loader(stream, 8, 0, drop_last=True)]
    assert len(batches) == 12 and sum(len(b) == 2 for b in batches) >= 10


def test_mirror_known_answer_and_twice_is_identity():
    rng = np.random.default_rng(0)
    s = make_sample(rng, POSE_NAMES.index("right_arm_up"), 0)
    vis = np.arange(14) % 3 > 0
    image, p2, p3, v = mirror_sample(s.image, s.pose_2d, s.pose_3d, vis)
    rw, lw = JOINT_INDEX["r_wrist"], JOINT_INDEX["l_wrist"]
    # The mirrored person's left wrist is where the right one was, reflected.
    np.testing.assert_allclose(p2[lw], [219.0 - s.pose_2d[rw, 0], s.pose_2d[rw, 1]])
    np.testing.assert_allclose(p3[lw], [-s.pose_3d[rw, 0], s.pose_3d[rw, 1], s.pose_3d[rw, 2]])
    assert v[lw] == vis[rw] and v[rw] == vis[lw]
    np.testing.assert_array_equal(image[:, 0], s.image[:, 219])
    back = mirror_sample(image, p2, p3, v)
    np.testing.assert_array_equal(back[0], s.image)
    np.testing.assert_allclose(back[1], s.pose_2d, atol=1e-4)  # float32 round trip of 219 - u
    np.testing.assert_array_equal(back[2], s.pose_3d)
    np.testing.assert_array_equal(back[3], vis)


def test_a_flipped_sample_gets_the_class_of_its_flipped_pose(tmp_path):
    # Classes: stand, right arm up, and its mirror image (left arm up), in the camera frame.
    stand, right_up = (view_pose(base_poses()[POSE_NAMES.index(n)], 0.0, 0.0, 6000.0)[0]
                       for n in ("stand", "right_arm_up"))
    left_up = mirror_sample(np.zeros((220, 220, 3), np.uint8), np.zeros((14, 2)), right_up, np.ones(14))[2]
    means = np.stack([stand, right_up, left_up]).astype(np.float32)
    classes = PoseClasses(means, np.zeros((3, 14, 2), np.float32), np.ones(3, np.int64))
    rng = np.random.default_rng(1)
    with ShardWriter(tmp_path / "shard-00000.tar") as w:
        for i in range(4):
            s = make_sample(rng, POSE_NAMES.index("right_arm_up"), i)
            w.write(f"{i}", encode_jpeg(s.image), s.label())
    shards = data.resolve_shards([tmp_path])
    plain = data.ShardStream(shards, "all", classes=classes)
    flipped = data.ShardStream(shards, "all", classes=classes, augment=Augment(1.0, 0.0, 0.0))
    assert [int(x["label"]) for x in plain] == [1] * 4
    items = list(flipped)
    assert [int(x["label"]) for x in items] == [2] * 4
    # The image was mirrored with the labels: the right wrist is drawn where pose_2d says.
    assert items[0]["pose_2d"][JOINT_INDEX["l_wrist"], 1] < items[0]["pose_2d"][JOINT_INDEX["l_hip"], 1] - 50


def test_zoom_moves_the_2d_pose_with_the_image():
    image = np.zeros((220, 220, 3), np.uint8)
    image[50, 60] = 255
    pose = np.tile([[60.0, 50.0]], (14, 1))
    zoomed, moved = zoom_sample(image, pose, 1.1)
    u, v = np.round(moved[0]).astype(int)
    assert zoomed[v, u].max() > 100
    np.testing.assert_allclose(moved[0], [109.5 + 1.1 * (60 - 109.5), 109.5 + 1.1 * (50 - 109.5)])


def test_shift_moves_the_content_and_the_2d_pose_by_whole_pixels():
    image = np.zeros((220, 220, 3), np.uint8)
    image[50, 60] = 255
    pose = np.tile([[60.0, 50.0]], (14, 1))
    shifted, moved = zoom_sample(image, pose, 1.0, (11.0, -7.0))
    np.testing.assert_allclose(moved[0], [71.0, 43.0])
    assert shifted[43, 71].max() == 255 and shifted[50, 60].max() == 0
    assert shifted[:, :11].max() == 0  # the border that came in is black


def test_shift_jitter_stays_in_range_and_leaves_other_runs_streams_alone():
    image = np.zeros((220, 220, 3), np.uint8)
    pose_2d, pose_3d, vis = np.full((14, 2), 110.0, np.float32), np.zeros((14, 3), np.float32), np.ones(14)
    shifts = [augment_sample(image, pose_2d, pose_3d, vis, Augment(0.0, 0.0, 0.0, shift_jitter=0.05),
                                  np.random.default_rng(i))[1][0] - 110.0 for i in range(200)]
    assert np.abs(shifts).max() <= 0.05 * 220 + 1e-4 and np.abs(shifts).max() > 0.9 * 0.05 * 220
    # Without a shift the draws are those of the code before it: flip, zoom, colour gains, in that order.
    rng, aug = np.random.default_rng(3), Augment(0.5, 0.2, 0.1)
    got = augment_sample(image + 100, pose_2d, pose_3d, vis, aug, np.random.default_rng(3))
    flipped, scale, gains = rng.random() < 0.5, rng.uniform(0.9, 1.1), rng.uniform(0.8, 1.2, 3)
    assert got[4] == flipped
    np.testing.assert_allclose(got[1][0, 1], 109.5 + scale * (110.0 - 109.5), atol=1e-4)
    np.testing.assert_array_equal(got[0][110, 110], np.clip(np.float32(100) * gains.astype(np.float32), 0, 255
                                                            ).astype(np.uint8))


def test_erase_rectangle_fills_one_rectangle_of_the_drawn_size_with_noise():
    image = np.full((220, 220, 3), 7, np.uint8)
    areas, aspects = [], []
    for seed in range(200):
        out = erase_rectangle(image, np.random.default_rng(seed))
        rows, cols = np.flatnonzero((out != 7).any(axis=(1, 2))), np.flatnonzero((out != 7).any(axis=(0, 2)))
        top, bottom, left, right = rows[0], rows[-1] + 1, cols[0], cols[-1] + 1
        outside = np.ones((220, 220), bool)
        outside[top:bottom, left:right] = False
        assert (out[outside] == 7).all()  # nothing changed outside the rectangle
        assert out[top:bottom, left:right].std() > 50  # uniform noise 0..255 inside (std 73.9)
        areas.append((bottom - top) * (right - left) / 220 ** 2)
        aspects.append((right - left) / (bottom - top))
    assert (image == 7).all()  # the input is left alone
    # Rounding to whole pixels and clipping to the image move the bounds by a little.
    assert 0.02 * 0.9 <= min(areas) and max(areas) <= 0.2 * 1.05 and max(areas) > 0.15
    assert 0.3 * 0.9 <= min(aspects) and max(aspects) <= 1.1 / 0.3 and min(aspects) < 0.5 < 2.0 < max(aspects)


def test_disguise_photo_by_hand_on_a_flat_image_and_it_blurs_an_edge():
    # Blurring and resampling leave a flat image flat: each output channel is an input channel's
    # gain and offset, from the same draws in the same order.
    flat = np.empty((30, 41, 3), np.uint8)
    flat[:] = [10, 100, 200]
    rng = np.random.default_rng(5)
    gains, offsets, order = rng.uniform(*DISGUISE_GAIN, 3), rng.uniform(-DISGUISE_OFFSET, DISGUISE_OFFSET, 3), \
        rng.permutation(3)
    want = np.clip(np.array([10.0, 100.0, 200.0]) * gains + offsets, 0, 255)[order]
    out = disguise_photo(flat, np.random.default_rng(5))
    assert out.shape == flat.shape and out.dtype == np.uint8
    assert np.abs(out.astype(float) - np.floor(want)).max() <= 1
    # A sharp edge comes out spread over several pixels, and the input is left alone.
    edge = np.zeros((40, 40, 3), np.uint8)
    edge[:, 20:] = 200
    soft = disguise_photo(edge, np.random.default_rng(0)).astype(float).mean(axis=(0, 2))
    assert ((soft > soft.min() + 5) & (soft < soft.max() - 5)).sum() >= 3
    assert edge[:, :20].max() == 0


def test_erase_prob_keeps_the_labels_and_the_draws_before_it():
    image = np.full((220, 220, 3), 100, np.uint8)
    pose_2d, pose_3d, vis = np.full((14, 2), 110.0, np.float32), np.zeros((14, 3), np.float32), np.ones(14)
    plain = augment_sample(image, pose_2d, pose_3d, vis, Augment(0.5, 0.2, 0.1), np.random.default_rng(5))
    erased = augment_sample(image, pose_2d, pose_3d, vis, Augment(0.5, 0.2, 0.1, erase_prob=1.0),
                                 np.random.default_rng(5))
    for a, b in zip(plain[1:], erased[1:]):
        np.testing.assert_array_equal(a, b)
    changed = (plain[0] != erased[0]).any(axis=2)
    assert 0.01 < changed.mean() <= 0.2 * 1.05
    never = [augment_sample(image, pose_2d, pose_3d, vis, Augment(0.0, 0.0, 0.0, erase_prob=0.0),
                                 np.random.default_rng(i))[0] for i in range(20)]
    assert all((im == 100).all() for im in never)


def test_roll_turns_the_image_with_the_labels():
    image = np.zeros((220, 220, 3), np.uint8)
    pose_3d = np.zeros((14, 3), np.float32)
    pose_3d[:, 1] = np.linspace(-700.0, 700.0, 14)
    pose_2d = np.stack([np.full(14, 109.5), 110 + np.linspace(-1, 1, 14) * 110 / 1.4], axis=1).astype(np.float32)
    image[int(round(pose_2d[0, 1])), 110] = 255  # a dot on the top joint
    rolled, r2, r3 = roll_sample(image, pose_2d, pose_3d, 90.0)
    u, v = np.round(r2[0]).astype(int)
    assert rolled[v - 1:v + 2, u - 1:u + 2].max() > 60  # the dot moved where the label says
    np.testing.assert_allclose(r3[:, 0], -pose_3d[:, 1], atol=1e-3)
    assert r2.dtype == np.float32 and r3.dtype == np.float32


def test_draw_rolls_share_and_range():
    rng = np.random.default_rng(0)
    angles = draw_rolls(Augment(roll_prob=0.25, tilt_deg=20.0), rng, 20000)
    # A quarter uniform over the circle (three quarters of which lie beyond 20 degrees), the rest tilts.
    assert abs(np.mean(np.abs(angles) > 20.0) - 0.25 * (160 / 180)) < 0.02
    assert np.abs(angles).max() <= 180.0 and np.abs(angles).max() > 170.0
    assert np.all(draw_rolls(Augment(tilt_deg=5.0), rng, 1000) <= 5.0)
    assert np.all(draw_rolls(NO_AUGMENT, rng, 100) == 0)
