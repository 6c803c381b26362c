"""The synthesis engine end to end on a small hand-built pool and pose library."""

from __future__ import annotations

import json

import numpy as np
import pytest

from shared.camera import CROP_SIZE, project_points, view_pose
from shared.errors import EmptyPoolError, InvalidInputError, ShapeError
from shared.blending import blend_weights, skeleton_distance, window_radius
from shared.matching import build_index, search
from shared.mocap import PoseLibrary
from shared.skeleton import NUM_JOINTS
from shared.sources import Pool, mirror_pose, mirror_visible
from shared.synthesis import compose_image, iter_samples, sample_key, select_poses, synthesize

# A standing person, world frame (mm, z up, torso centre near the origin).
STANDING_3D = np.array([
    [-100, 0, -900], [-100, 10, -480], [-100, 0, -50], [100, 0, -50], [100, 10, -480], [100, 0, -900],
    [-250, 0, 0], [-220, 0, 250], [-180, 0, 450], [180, 0, 450], [220, 0, 250], [250, 0, 0],
    [0, 0, 500], [0, 0, 750],
], np.float64)


def make_library(n: int = 6, seed: int = 0) -> PoseLibrary:
    rng = np.random.default_rng(seed)
    poses = STANDING_3D[None] + rng.normal(0, 60, (n, NUM_JOINTS, 3))
    return PoseLibrary(poses.astype(np.float32), [f"test/seq{k % 2}" for k in range(n)], np.arange(n) * 10)


def make_pool(n_images: int = 12, seed: int = 0) -> Pool:
    """Projected views of the library's kind of pose on 80x100 gradient images, mirrored too."""
    rng = np.random.default_rng(seed)
    w, h = 80, 100
    poses, images = [], []
    for k in range(n_images):
        _, crop, _ = view_pose(STANDING_3D + rng.normal(0, 60, (NUM_JOINTS, 3)), rng.uniform(0, 360),
                               rng.uniform(-30, 30), 5000.0)
        poses.append((crop - 110.0) * 0.45 + [w / 2, h / 2])
        ys, xs = np.mgrid[0:h, 0:w]
        tint = rng.integers(0, 120, 3)
        images.append(np.clip(np.stack([xs * 2, ys * 2, xs + ys], -1) + tint, 0, 255).astype(np.uint8))
    poses = np.array(poses, np.float32)
    visible = rng.random((n_images, NUM_JOINTS)) > 0.1
    return Pool(
        poses=np.concatenate([poses, mirror_pose(poses, w)]),
        visible=np.concatenate([visible, mirror_visible(visible)]),
        image_index=np.tile(np.arange(n_images), 2),
        mirrored=np.repeat([False, True], n_images),
        images=images,
        ids=[f"test/im{k}" for k in range(n_images)] + [f"test/im{k}#m" for k in range(n_images)],
    )


@pytest.fixture(scope="module")
def index():
    return build_index(make_pool())


def one_view(k: int = 0):
    return view_pose(make_library().poses[k].astype(np.float64), 30.0, 10.0, 6000.0)


def test_synthesize_shapes_dtypes_and_projection(index):
    pose_3d, pose_2d, camera = one_view()
    sample = synthesize(pose_3d, camera, index, np.random.default_rng(0), mocap_id="test/seq0", frame=7)
    assert sample.image.shape == (CROP_SIZE, CROP_SIZE, 3) and sample.image.dtype == np.uint8
    assert sample.pose_2d.shape == (NUM_JOINTS, 2) and sample.pose_2d.dtype == np.float32
    assert sample.pose_3d.shape == (NUM_JOINTS, 3) and sample.pose_3d.dtype == np.float32
    assert sample.visibility.dtype == bool and sample.visibility.all()
    np.testing.assert_allclose(project_points(sample.pose_3d.astype(np.float64), sample.camera), sample.pose_2d,
                               atol=0.01)
    np.testing.assert_allclose(sample.pose_2d, pose_2d, atol=1e-3)
    assert len(sample.source_ids) == NUM_JOINTS and set(sample.source_ids) <= set(index.pool.ids)
    label = json.loads(json.dumps(sample.label()))
    assert label["mocap"] == {"id": "test/seq0", "frame": 7} and len(label["pose_2d"]) == NUM_JOINTS
    # Not an empty canvas: the pixels come from the pool's gradient images.
    assert sample.image.std() > 5


def test_compose_image_uses_the_matched_pixels(index):
    _, pose_2d, _ = one_view(1)
    timings: dict[str, float] = {}
    composite = compose_image(index, pose_2d, timings=timings)
    assert set(timings) == {"search", "maps", "warp", "blend"}
    used = np.unique(composite.index)
    # Wherever the index picks j, the mosaic is that aligned image.
    for j in used:
        sel = composite.index == j
        np.testing.assert_array_equal(composite.mosaic[sel], composite.warped[j][sel])
    # Where a pixel's whole window has one index, blending leaves the mosaic's pixel as it is.
    radius = window_radius(skeleton_distance(pose_2d))
    pure = blend_weights(composite.index, radius, NUM_JOINTS).max(axis=0) == 1.0
    assert 0 < pure.sum() < pure.size
    np.testing.assert_array_equal(composite.image[pure], composite.mosaic[pure])
    np.testing.assert_array_equal(composite.matches, search(index, pose_2d)[0])


def test_the_image_depends_on_the_3d_pose_only_through_its_projection(index):
    # Each joint moved along its own ray from the camera centre: the same 2D pose, other depths.
    pose_3d, _, camera = one_view(2)
    centre = np.array([0.0, 0.0, -camera.distance_mm])
    along_ray = centre + (pose_3d - centre) * np.linspace(0.9, 1.1, NUM_JOINTS)[:, None]
    a = synthesize(pose_3d, camera, index, np.random.default_rng(0))
    b = synthesize(along_ray, camera, index, np.random.default_rng(1))
    assert np.abs(a.pose_3d[:, 2] - b.pose_3d[:, 2]).max() > 500
    np.testing.assert_allclose(a.pose_2d, b.pose_2d, atol=1e-3)
    # So no image model can tell these 3D poses apart: the image carries no depth beyond the 2D pose.
    np.testing.assert_array_equal(a.image, b.image)
    assert a.source_ids == b.source_ids


def test_synthesize_rejects_bad_poses(index):
    pose_3d, _, camera = one_view()
    bad = pose_3d.copy()
    bad[3, 0] = np.nan
    with pytest.raises(InvalidInputError):
        synthesize(bad, camera, index, np.random.default_rng(0))
    with pytest.raises(ShapeError):
        synthesize(pose_3d[:13], camera, index, np.random.default_rng(0))
    behind = pose_3d.copy()
    behind[0, 2] = -camera.distance_mm - 10
    with pytest.raises(InvalidInputError, match="behind"):
        synthesize(behind, camera, index, np.random.default_rng(0))


def test_empty_pool_and_empty_library_raise():
    empty = Pool(np.zeros((0, NUM_JOINTS, 2), np.float32), np.zeros((0, NUM_JOINTS), bool), np.zeros(0, np.int64),
                 np.zeros(0, bool), [], [])
    with pytest.raises(EmptyPoolError):
        build_index(empty)
    library = PoseLibrary(np.zeros((0, NUM_JOINTS, 3), np.float32), [], np.zeros(0, np.int64))
    with pytest.raises(EmptyPoolError):
        list(iter_samples(library, build_index(make_pool(3)), 0, 1, 1, 0, 1))


def test_iter_samples_is_independent_of_chunking(index):
    library = make_library()
    args = dict(library=library, index=index, seed=11, num_poses=4, views_per_pose=3)
    whole = list(iter_samples(**args, start=0, stop=10))
    parts = list(iter_samples(**args, start=0, stop=5)) + list(iter_samples(**args, start=5, stop=10))
    assert [n for n, _ in whole] == list(range(10)) == [n for n, _ in parts]
    for (_, a), (_, b) in zip(whole, parts):
        assert a.label() == b.label()
        np.testing.assert_array_equal(a.image, b.image)
    # Views of one pose share the MoCap frame; cameras differ per image.
    poses = select_poses(len(library), 4, 11)
    for n, sample in whole:
        assert sample.frame == int(library.frames[poses[n // 3]])
    assert len({s.camera.azimuth_deg for _, s in whole}) == 10


def test_select_poses_permutes_then_draws_with_replacement():
    picked = select_poses(10, 10, seed=3)
    assert sorted(picked) == list(range(10))
    assert len(set(select_poses(10, 6, seed=3))) == 6
    assert np.array_equal(select_poses(10, 6, seed=3), select_poses(10, 6, seed=3))
    many = select_poses(4, 25, seed=3)
    assert len(many) == 25 and set(many) <= set(range(4))


def test_iter_samples_rejects_bad_ranges(index):
    library = make_library()
    with pytest.raises(InvalidInputError):
        list(iter_samples(library, index, 0, 2, 2, 3, 5))  # stop beyond 4 images
    with pytest.raises(InvalidInputError):
        list(iter_samples(library, index, 0, 2, 2, 3, 2))
    with pytest.raises(InvalidInputError):
        list(iter_samples(library, index, 0, 0, 2, 0, 0))
    with pytest.raises(InvalidInputError):
        list(iter_samples(library, index, -1, 2, 2, 0, 1))


def test_sample_key_sorts_by_number():
    assert sample_key(0) == "000000000" and sample_key(123) == "000000123"
    keys = [sample_key(n) for n in (5, 40, 300, 2000)]
    assert keys == sorted(keys)
