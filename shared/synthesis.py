"""The synthesis engine: one MoCap pose under one camera -> one sample
(paper section 2), and the deterministic job-level sample generator.

``compose_image`` runs the stages for a 2D query pose p in the 220 frame:
``matching.search`` (one pool match per joint, Eq. 1-3), ``mosaic`` (warped
images, probability maps, index map) and ``blending``. ``synthesize`` wraps
it for a camera-frame 3D pose and returns a ``Sample``. ``iter_samples`` maps
global image numbers to samples deterministically, so that any split of a
job into chunks gives the same samples.

Visibility of a synthetic pose: every joint is marked visible. The joints
come from MoCap, so their positions are known, and the normalisation box puts
all of them inside the 220 frame by construction; the mosaic places image
content for every joint (self-occlusion in the rendered view is not modelled,
as in the paper).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np

from shared import blending, mosaic
from shared.camera import CROP_SIZE, Camera, project_points, sample_views, view_pose
from shared.errors import EmptyPoolError, InvalidInputError, ShapeError
from shared.matching import PoolIndex, search
from shared.mocap import PoseLibrary
from shared.shards import ShardWriter, encode_jpeg, sample_label
from shared.skeleton import NUM_JOINTS

#: Probability maps are evaluated every MAP_STEP px and upsampled (mosaic.py):
#: 4 px is a tenth of a thigh in the 220 frame, and saves ~3 ms per image
#: against 2 px (benchmarks/synth_bench.py).
MAP_STEP = 4


@dataclass
class Sample:
    """One synthetic training sample.

    image: (220, 220, 3) uint8 BGR.
    pose_2d: (14, 2) float32 px in the 220x220 frame.
    pose_3d: (14, 3) float32 mm, camera frame, torso-centred.
    visibility: (14,) bool.
    camera: the view, with 220-box intrinsics (project_points(pose_3d) == pose_2d).
    source_ids: 14 pool entry ids, the image used for each joint's match.
    mocap_id: id of the MoCap sequence; frame: frame index in it.
    """

    image: np.ndarray
    pose_2d: np.ndarray
    pose_3d: np.ndarray
    visibility: np.ndarray
    camera: Camera
    source_ids: list[str]
    mocap_id: str
    frame: int

    def label(self) -> dict:
        """The JSON label stored next to the image in a shard (docs/design.md)."""
        return sample_label(self.pose_2d, self.pose_3d, self.visibility, camera=self.camera.to_dict(),
                            mocap={"id": self.mocap_id, "frame": int(self.frame)}, source_ids=list(self.source_ids))


@dataclass
class Composite:
    """Everything ``compose_image`` made for one query pose.

    image: (220, 220, 3) uint8 blended result; warped: (14, 220, 220, 3)
    uint8 aligned images I'_j, each warped only where blending reads it (the
    ``blending.window_support`` of its index region; zero elsewhere, and
    all zero for the joints the index never picks);
    index: (220, 220) int64 index map into the joints; matches: (14,) pool
    entry per joint; costs: (14,) px Eq. 2 costs.
    """

    image: np.ndarray
    warped: np.ndarray
    index: np.ndarray
    matches: np.ndarray
    costs: np.ndarray

    @property
    def mosaic(self) -> np.ndarray:
        """(220, 220, 3) uint8: the unblended mosaic (paper Eq. 5)."""
        return mosaic.compose_mosaic(self.warped, self.index)


@contextmanager
def _timed(timings: dict[str, float] | None, stage: str, clock: Callable[[], float]):
    """Add the block's time by ``clock`` (ms) to ``timings[stage]`` when timings is given."""
    start = clock()
    yield
    if timings is not None:
        timings[stage] = timings.get(stage, 0.0) + 1e3 * (clock() - start)


def compose_image(index: PoolIndex, pose_2d: np.ndarray, size: int = CROP_SIZE,
                  timings: dict[str, float] | None = None,
                  clock: Callable[[], float] = time.perf_counter) -> Composite:
    """Synthesise the image of one 2D pose from the pool (paper section 2).

    index: the searched pool; pose_2d: (14, 2) px in the size x size frame.
    timings: if given, per-stage times (ms, by ``clock``: wall time by
    default) are added to it under "search", "maps", "warp", "blend".
    """
    pool = index.pool
    with _timed(timings, "search", clock):
        matches, transforms, costs = search(index, pose_2d)
    with _timed(timings, "maps", clock):
        stored = [pool.images[int(pool.image_index[m])] for m in matches]
        affines = [mosaic.source_affine(t, im.shape[1], bool(pool.mirrored[m]))
                   for m, t, im in zip(matches, transforms, stored)]
        covered = mosaic.coverage_masks([im.shape for im in stored], affines, size)
        aligned = mosaic.align_pose(np.asarray(pool.poses[matches], np.float64), transforms)
        vertices, values = mosaic.map_vertices(pose_2d, aligned, pool.visible[matches])
        maps = mosaic.probability_maps(vertices, values, size, MAP_STEP)
        index_map = mosaic.index_map(maps, covered)
        radius = blending.window_radius(blending.skeleton_distance(pose_2d, size))
    with _timed(timings, "warp", clock):
        # Blending reads image j only where a window meets index == j: warp just that box.
        warped = np.zeros((NUM_JOINTS, size, size, 3), np.uint8)
        for j, box in enumerate(blending.window_supports(index_map, NUM_JOINTS, int(radius.max()))):
            if box is not None:
                x0, y0, x1, y1 = box
                warped[j, y0:y1, x0:x1] = mosaic.warp_entry(stored[j], affines[j], size, box)
    with _timed(timings, "blend", clock):
        image = blending.blend_images(warped, index_map, radius)
    return Composite(image=image, warped=warped, index=index_map, matches=matches, costs=costs)


def synthesize(pose_3d: np.ndarray, camera: Camera, index: PoolIndex, rng: np.random.Generator,
               mocap_id: str = "", frame: int = 0) -> Sample:
    """One synthetic sample of a 3D pose seen by a camera.

    pose_3d: (14, 3) mm, camera frame, torso-centred; camera: with 220-box
    intrinsics (``camera.view_pose``), so pose_2d = project_points(pose_3d,
    camera) lies in the 220 frame. rng: the image's own generator; the
    engine itself is deterministic and draws nothing from it (the search is
    exact), which keeps a sample a function of pose and camera alone.
    Raises ShapeError / InvalidInputError for a bad pose (NaN, behind the
    camera) and EmptyPoolError for an empty pool.
    """
    pose_3d = np.asarray(pose_3d, np.float64)
    if pose_3d.shape != (NUM_JOINTS, 3):
        raise ShapeError("pose_3d", (NUM_JOINTS, 3), pose_3d.shape)
    if not np.all(np.isfinite(pose_3d)):
        raise InvalidInputError("pose_3d contains NaN or inf")
    if np.any(pose_3d[:, 2] + camera.distance_mm <= 0):
        raise InvalidInputError("pose_3d has joints behind the camera")
    if len(index) == 0:
        raise EmptyPoolError("the 2D pool is empty")
    pose_2d = project_points(pose_3d, camera)
    composite = compose_image(index, pose_2d)
    return Sample(
        image=composite.image,
        pose_2d=pose_2d.astype(np.float32),
        pose_3d=pose_3d.astype(np.float32),
        visibility=np.ones(NUM_JOINTS, bool),
        camera=camera,
        source_ids=[index.pool.ids[int(m)] for m in composite.matches],
        mocap_id=mocap_id,
        frame=int(frame),
    )


def sample_key(n: int) -> str:
    """The shard key of global image number n (zero-padded, sorts by n)."""
    return f"{n:09d}"


def select_poses(num_library: int, num_poses: int, seed: int) -> np.ndarray:
    """(num_poses,) library indices of a job's poses.

    A permutation of the library from ``np.random.default_rng(seed)``, cut to
    num_poses; drawn with replacement only when num_poses exceeds the library.
    """
    rng = np.random.default_rng(seed)
    if num_poses <= num_library:
        return rng.permutation(num_library)[:num_poses]
    return rng.integers(0, num_library, num_poses)


def iter_samples(library: PoseLibrary, index: PoolIndex, seed: int, num_poses: int, views_per_pose: int,
                 start: int, stop: int) -> Iterator[tuple[int, Sample]]:
    """Yield (n, sample) for the job's global image numbers n in [start, stop).

    Image n shows pose ``select_poses(...)[n // views_per_pose]`` from a
    camera drawn by ``camera.sample_views`` with ``np.random.default_rng([seed,
    n])``, so each image depends on (seed, n) only and a chunk's samples do
    not depend on how the job was split. The job has num_poses *
    views_per_pose images.
    """
    total = num_poses * views_per_pose
    if num_poses < 1 or views_per_pose < 1:
        raise InvalidInputError("num_poses and views_per_pose must be >= 1",
                                num_poses=num_poses, views_per_pose=views_per_pose)
    if seed < 0:
        raise InvalidInputError(f"seed must be >= 0, got {seed}", seed=seed)
    if not 0 <= start <= stop <= total:
        raise InvalidInputError(f"image range [{start}, {stop}) is not inside [0, {total})",
                                start=start, stop=stop, total=total)
    if len(library) == 0:
        raise EmptyPoolError("the pose library is empty")
    poses = select_poses(len(library), num_poses, seed)
    for n in range(start, stop):
        k = int(poses[n // views_per_pose])
        rng = np.random.default_rng([seed, n])
        azimuth, elevation, distance = (float(x[0]) for x in sample_views(rng, 1))
        pose_3d, _, camera = view_pose(np.asarray(library.poses[k], np.float64), azimuth, elevation, distance)
        yield n, synthesize(pose_3d, camera, index, rng, mocap_id=library.ids[k], frame=int(library.frames[k]))


def write_shard(path, library: PoseLibrary, index: PoolIndex, seed: int, num_poses: int, views_per_pose: int,
                start: int, stop: int, on_sample: Callable[[int], None] | None = None) -> int:
    """Synthesise the job's images [start, stop) into one shard at ``path`` (atomically).

    ``on_sample(n)`` is called after each sample is written (progress). Returns
    the number of samples written, always stop - start: a shortfall removes the
    shard and raises RuntimeError, so no short shard ever appears.
    """
    with ShardWriter(path) as writer:
        for n, sample in iter_samples(library, index, seed, num_poses, views_per_pose, start, stop):
            writer.write(sample_key(n), encode_jpeg(sample.image), sample.label())
            if on_sample is not None:
                on_sample(n)
        if writer.count != stop - start:
            raise RuntimeError(f"synthesis gave {writer.count} samples for [{start}, {stop})")
    return writer.count
