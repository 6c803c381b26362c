"""Settings of the synth service (API and workers), from ``SYNTH_*`` variables.

The data and output roots have no sensible default, so a process started
without them fails at start-up with pydantic's list of missing fields.
"""

from __future__ import annotations

from functools import lru_cache
from pathlib import Path

from pydantic import DirectoryPath, Field, SecretStr, field_validator
from pydantic_settings import BaseSettings, SettingsConfigDict


class Settings(BaseSettings):
    """One set of settings for ``services.synth.api`` and ``services.synth.worker``."""

    model_config = SettingsConfigDict(env_prefix="SYNTH_", extra="ignore")

    redis_url: str = "redis://127.0.0.1:6379/0"
    data_root: DirectoryPath = Field(description="Sources in a spec resolve under this folder only.")
    output_root: Path = Field(description="Outputs in a spec resolve under this folder only.")
    api_token: SecretStr | None = Field(
        None, description="When set, POST and DELETE need 'Authorization: Bearer <token>'.")

    queue: str = "synth"
    max_poses: int = Field(200_000, ge=1, description="Largest num_poses a spec may ask for.")
    max_shard_size: int = Field(100_000, ge=1)
    max_chunks: int = Field(10_000, ge=1, description="Most shards (RQ chunk jobs) one job may have.")
    max_total_images: int = Field(
        10_000_000, ge=1, description="Most images (num_poses x views_per_pose) one job may have.")
    bytes_per_image: int = Field(
        20_000, ge=1, description="Estimated bytes of one sample in a shard (a 220x220 JPEG and its "
                                  "label); a job whose total x this exceeds the free space is refused.")
    enqueue_window: int = Field(
        128, ge=1, description="Most unfinished chunks of one job in the RQ queue at a time; the rest are "
                               "enqueued as chunks finish.")
    redis_timeout_s: float = Field(
        2.0, gt=0, description="The API's Redis connect and socket timeout (one retry): a stalled Redis "
                               "gives a 503 within about twice this.")
    submit_deadline_s: float = Field(
        1.0, gt=0, description="A submission Redis runs later than this after the API read its clock "
                               "does nothing (the API has answered 503 by then).")
    job_ttl_s: int = Field(7 * 24 * 3600, ge=60, description="How long job records stay in Redis.")
    recent_jobs: int = Field(100, ge=1, description="How many jobs GET /synthesize lists.")

    chunk_timeout_s: int = Field(3600, ge=1, description="RQ job_timeout of one chunk (one shard).")
    chunk_retries: int = Field(3, ge=0, description="RQ Retry(max=...) of a failed or abandoned chunk.")
    heartbeat_s: float = Field(
        10.0, gt=0, description="A busy worker refreshes its chunk's lease this often; a chunk whose "
                                "lease is 3 heartbeats old is abandoned and re-enqueued.")
    maintenance_s: int = Field(30, ge=1, description="How often an idle worker looks for abandoned chunks.")
    cache_size: int = Field(2, ge=1, description="Source sets whose pool and library a worker keeps loaded.")
    alive_file: Path | None = Field(
        None, description="When set, a worker touches this file at each of its RQ heartbeats; "
                          "'python -m services.synth.worker --check-alive' (the container healthcheck) "
                          "reads its age.")

    @field_validator("api_token", mode="before")
    @classmethod
    def _empty_token_is_none(cls, value: object) -> object:
        # Compose passes SYNTH_API_TOKEN=${SYNTH_API_TOKEN:-}: empty means "no token", not "the empty token".
        return None if value == "" else value

    @property
    def alive_s(self) -> int:
        """Age of ``alive_file`` past which a worker counts as not alive (two idle heartbeat periods)."""
        return 2 * (self.maintenance_s + 15)

    @property
    def lease_s(self) -> int:
        """Seconds after the last heartbeat at which a running chunk counts as abandoned."""
        return max(1, round(3 * self.heartbeat_s))


@lru_cache(maxsize=1)
def get_settings() -> Settings:
    """The process's Settings, read from the environment once."""
    return Settings()
