"""Request and response models of the synth API (pydantic).

The job spec is validated here once; paths are checked against the roots by
``jobs.resolve_spec_paths`` because that needs the settings.
"""

from __future__ import annotations

from enum import Enum
from typing import Annotated, Literal

from pydantic import BaseModel, ConfigDict, Field

# The formats shared.mocap.build_library and shared.sources.load_pool read (MOCAP_FORMATS,
# FORMATS); spelled out here for the OpenAPI schema, and tests/services/synth/test_jobs.py checks they agree.
MocapFormat = Literal["bvh", "h36m"]
ImageFormat = Literal["lsp", "coco", "mpii"]

SourcePath = Annotated[str, Field(min_length=1, max_length=1024,
                                  description="Relative to SYNTH_DATA_ROOT.")]


class JobState(str, Enum):
    """Life cycle of a synthesis job."""

    queued = "queued"
    running = "running"
    finished = "finished"
    failed = "failed"
    cancelled = "cancelled"

    @property
    def is_terminal(self) -> bool:
        return self in (JobState.finished, JobState.failed, JobState.cancelled)


class MocapSource(BaseModel):
    """A MoCap source: a BVH file or folder, or a Human3.6M npz file or folder."""

    model_config = ConfigDict(extra="forbid")
    format: MocapFormat
    path: SourcePath


class ImageSource(BaseModel):
    """A 2D source: an LSP/LSPET folder, a COCO json or an MPII json."""

    model_config = ConfigDict(extra="forbid")
    format: ImageFormat
    path: SourcePath


class SynthesisSpec(BaseModel):
    """What to synthesise: num_poses x views_per_pose images, in shards of shard_size."""

    model_config = ConfigDict(extra="forbid", json_schema_extra={"examples": [{
        "mocap_sources": [{"format": "bvh", "path": "cmu/walk"}],
        "image_sources": [{"format": "lsp", "path": "lspet"}],
        "num_poses": 100, "views_per_pose": 180, "seed": 0, "shard_size": 1000,
        "output": "runs/walk-lspet", "max_images": 2000}]})

    mocap_sources: list[MocapSource] = Field(min_length=1, max_length=64)
    image_sources: list[ImageSource] = Field(min_length=1, max_length=64)
    num_poses: int = Field(gt=0, description="MoCap poses drawn from the library (at most SYNTH_MAX_POSES).")
    views_per_pose: int = Field(180, ge=1, le=3600, description="Virtual cameras per pose (paper: 180).")
    seed: int = Field(0, ge=0, le=2**63 - 1)
    shard_size: int = Field(1000, ge=1, description="Images per shard (at most SYNTH_MAX_SHARD_SIZE).")
    output: str = Field(min_length=1, max_length=512, pattern=r"^[A-Za-z0-9_.\-]+(/[A-Za-z0-9_.\-]+)*$",
                        description="Output folder, relative to SYNTH_OUTPUT_ROOT.")
    max_images: int | None = Field(None, ge=1, description="Cap on the 2D images loaded into the pool.")
    mirror: bool = Field(True, description="Add the left/right mirror of every pool image.")

    @property
    def total_images(self) -> int:
        return self.num_poses * self.views_per_pose

    @property
    def num_chunks(self) -> int:
        return -(-self.total_images // self.shard_size)


class SubmitResponse(BaseModel):
    job_id: str
    state: JobState
    status_url: str
    total_images: int
    num_chunks: int


class Progress(BaseModel):
    done: int = Field(description="Images in shards written so far.")
    total: int
    chunks_done: int
    chunks_total: int


class ChunkError(BaseModel):
    chunk: int
    message: str
    attempts_left: int
    at: float = Field(description="Unix time.")


class Timings(BaseModel):
    created_at: float
    started_at: float | None = None
    ended_at: float | None = None
    elapsed_s: float | None = Field(None, description="From the first chunk's start to the end (or now).")
    chunk_s: float = Field(0.0, description="Sum of the successful chunks' run times.")


class JobStatus(BaseModel):
    job_id: str
    state: JobState
    spec: SynthesisSpec
    progress: Progress
    shards: list[str] = Field(description="Shard names written so far, sorted.")
    errors: list[ChunkError]
    failure: str | None = Field(None, description="Why the job failed, when it did.")
    manifest: str | None = Field(None, description="Path of manifest.json under SYNTH_OUTPUT_ROOT, once finished.")
    timings: Timings


class JobList(BaseModel):
    jobs: list[JobStatus]
