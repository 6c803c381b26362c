"""The train service's one Settings: every default of the CLI and the RQ jobs (env prefix TRAIN_).

Lists are given as JSON in the environment, e.g.
``TRAIN_SHARDS='["/data/shards/a", "/data/shards/b"]'``.
"""

from __future__ import annotations

from pathlib import Path
from typing import Literal

from pydantic import Field, model_validator
from pydantic_settings import BaseSettings, SettingsConfigDict

Arch = Literal["alexnet", "compact"]
Head = Literal["classifier", "regressor", "hybrid"]
Precision = Literal["auto", "fp32", "bf16"]
#: The hybrid head's default weight of the 2D loss (``Settings.pose_2d_weight``).
POSE_2D_WEIGHT = 10.0
#: The growable parts of the hybrid head's 2D branch (``models.GROWABLE``): the other heads have none.
BRANCH_PARTS = ("context_blocks", "global_context", "refine_blocks")


class Settings(BaseSettings):
    model_config = SettingsConfigDict(env_prefix="TRAIN_", extra="ignore")

    # Data.
    shards: list[Path] = Field(default_factory=list,
                               description="shard directories (or single .tar shards) to train on")
    val_fraction: float = Field(0.05, ge=0.0, lt=1.0, description="share of MoCap poses held out")
    shuffle_buffer: int = Field(2000, ge=1, description="samples in the streaming shuffle buffer")
    num_workers: int = Field(2, ge=0, description="DataLoader worker processes")

    # Model.
    init_from: Path | None = Field(None, description="start from this run's weights and classes (checkpoint or "
                                   "run directory) instead of from scratch: fine-tuning")
    arch: Arch = "compact"
    head: Head = "classifier"
    num_classes: int = Field(5000, ge=1, description="K, the number of pose classes (paper: 5000)")
    context_blocks: int = Field(0, ge=0, le=12, description="hybrid head: dilated convolutions in the 2D branch's "
                                "context path (0: none); --init-from a checkpoint without them grows them, "
                                "starting at zero")
    backbone_blocks: int = Field(0, ge=0, le=4, description="residual blocks after each tapped backbone layer "
                                 "(0: none); --init-from a checkpoint with fewer (or none) appends the rest, each "
                                 "starting as the identity")
    global_context: int = Field(0, ge=0, le=1, description="hybrid head: 1 lets the 2D branch read the backbone's "
                                "embedding (a linear map of it added at every cell); --init-from a checkpoint "
                                "without it grows it, starting at zero")
    refine_blocks: int = Field(0, ge=0, le=8, description="hybrid head: dilated convolutions of a second stage that "
                               "refines the 2D branch's heatmaps from its features and all 14 joints' scores (0: "
                               "none); --init-from a checkpoint without it grows it, starting at zero")
    kmeans_batch_size: int = Field(4096, ge=16)

    # Optimisation.
    batch_size: int = Field(64, ge=1)
    lr: float = Field(1e-3, gt=0.0)
    weight_decay: float = Field(1e-4, ge=0.0)
    warmup_steps: int = Field(200, ge=0)
    decay_steps: int = Field(20000, ge=1, description="cosine decay horizon, independent of max_steps")
    max_steps: int = Field(20000, ge=1, description="stop after this global step (resume continues to it)")
    seed: int = 0
    device: str = Field("auto", description="auto | cpu | cuda | cuda:N")
    precision: Precision = Field("fp32", description="training arithmetic: bf16 runs the forward pass under "
                                 "bfloat16 autocast (weights, gradients, optimiser and losses stay float32); "
                                 "auto: bf16 where the device computes it natively (CUDA with bf16, a CPU with "
                                 "AVX-512 BF16 or AMX), else fp32")

    # Augmentation (training split only).
    flip_prob: float = Field(0.5, ge=0.0, le=1.0)
    colour_jitter: float = Field(0.2, ge=0.0, lt=1.0, description="max relative gain per channel")
    scale_jitter: float = Field(0.1, ge=0.0, lt=0.5, description="max relative zoom about the centre")
    shift_jitter: float = Field(0.0, ge=0.0, lt=0.5, description="max shift of the content along each axis, as a "
                                "share of the crop's side (a person off the crop's centre)")
    erase_prob: float = Field(0.0, ge=0.0, le=1.0, description="share of samples with a random rectangle (0.02 "
                              "to 0.2 of the crop's area) filled with noise, the labels kept: an occluder "
                              "(random erasing)")
    roll_prob: float = Field(0.0, ge=0.0, le=1.0, description="share of samples whose camera rolls by any angle "
                             "(the classes are fitted on poses rolled the same way)")
    tilt_deg: float = Field(0.0, ge=0.0, le=180.0, description="the other samples' camera tilts by up to this, degrees")

    pose_2d_weight: float = Field(POSE_2D_WEIGHT, ge=0.0, description="hybrid head: weight of the 2D branch's L1 loss "
                                  "(px / 220, summed over u and v, mean over the visible joints) beside the "
                                  "cross-entropy")
    heatmap_weight: float = Field(0.0, ge=0.0, description="hybrid head: weight of a cross-entropy between each "
                                  "visible joint's heatmap (a softmax over its cells) and a Gaussian of one cell "
                                  "about the annotated joint, mean over those inside the box; 0: off (the L1 alone "
                                  "leaves how the heatmap spreads around its mean free)")
    soft_label_px: float = Field(0.0, ge=0.0, description="lifted real photos train toward softmax(-2D fit / this) "
                                 "over the classes (px); 0: their one best class")

    # Bookkeeping.
    run_dir: Path = Path("runs/train")
    checkpoint_every: int = Field(500, ge=1)
    log_every: int = Field(20, ge=1)
    eval_every: int = Field(1000, ge=1)
    val_batches: int = Field(50, ge=1, description="validation batches per evaluation during fit")

    # Evaluation and export.
    eval_batch_size: int = Field(32, ge=1)
    oracle_k: int | None = Field(None, ge=1, description="hypotheses the best-of-k oracle may pick (None: all T)")
    model_id: str | None = Field(None, description="model card id; default pose-{arch}-{head}-k{K}")

    @model_validator(mode="after")
    def _context_needs_the_hybrid_head(self) -> "Settings":
        for part in BRANCH_PARTS:
            if getattr(self, part) and self.head != "hybrid":
                raise ValueError(f"{part} belongs to the hybrid head's 2D branch, not to a {self.head!r} head")
        return self
