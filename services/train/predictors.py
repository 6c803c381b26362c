"""The predictors that evaluation runs: the ONNX artifact, a torch graph, the mean pose, MediaPipe BlazePose.

Every predictor takes (B, 3, 220, 220) float32 RGB 0..255 and answers the
four outputs of the model-card contract (``shared.modelcard``).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

import numpy as np
import torch

from services.common.onnx_model import open_session, session_options
from services.train.checkpoint import graph_from_checkpoint, load_checkpoint
from shared.annotations import coco_to_lsp
from shared.errors import InvalidInputError, ShapeError
from shared.modelcard import MAX_TOP_K, OUTPUT_NAMES
from shared.skeleton import COCO_KEYPOINTS, NUM_JOINTS


class Predictor(Protocol):
    """Anything that answers the model-card outputs for a batch of 220 crops."""

    name: str
    top_k: int

    def predict(self, images: np.ndarray) -> dict[str, np.ndarray]:
        """images (B, 3, 220, 220) float32 RGB 0..255 -> {scores, class_ids, poses_3d, poses_2d}."""


class OnnxPredictor:
    """The shipped artifact: ``model.onnx`` under onnxruntime, checked against its card."""

    def __init__(self, model_dir: str | os.PathLike, threads: int = 2) -> None:
        self.card, self.session = open_session(model_dir, session_options(threads, 1))
        self.name = f"onnx:{self.card['id']}"
        self.top_k = int(self.card["top_k"])

    def predict(self, images: np.ndarray) -> dict[str, np.ndarray]:
        outs = self.session.run(OUTPUT_NAMES, {"image": np.ascontiguousarray(images, np.float32)})
        return dict(zip(OUTPUT_NAMES, outs))


def answer_arrays(outs: Sequence[torch.Tensor]) -> dict[str, np.ndarray]:
    """An ``ExportGraph``'s outputs, as the ONNX session names them (``OUTPUT_NAMES``)."""
    return {name: t.cpu().numpy() for name, t in zip(OUTPUT_NAMES, outs)}


class TorchPredictor:
    """An ``ExportGraph`` run by torch (the graph before export)."""

    def __init__(self, graph: torch.nn.Module, device: str | torch.device = "cpu", name: str = "torch",
                 classes=None) -> None:
        self.graph = graph.to(device).eval()
        self.device = torch.device(device)
        self.name = name
        self.top_k = int(graph.top_k)
        self.classes = classes

    @classmethod
    def from_checkpoint(cls, path: str | os.PathLike, device: str = "cpu", top_k: int = MAX_TOP_K
                        ) -> TorchPredictor:
        ckpt = load_checkpoint(path)
        graph, classes = graph_from_checkpoint(ckpt, top_k)
        return cls(graph, device, name=f"torch:{Path(path).name}@{ckpt['step']}", classes=classes)

    @torch.no_grad()
    def predict(self, images: np.ndarray) -> dict[str, np.ndarray]:
        x = torch.as_tensor(np.asarray(images, np.float32), device=self.device)
        return answer_arrays(self.graph(x))


class MeanPosePredictor:
    """The baseline that answers the training-set mean pose for every image.

    mean_2d: (14, 2) px in the 220 box; mean_3d: (14, 3) mm.
    """

    def __init__(self, mean_2d: np.ndarray, mean_3d: np.ndarray) -> None:
        self.mean_2d = np.asarray(mean_2d, np.float32).reshape(NUM_JOINTS, 2)
        self.mean_3d = np.asarray(mean_3d, np.float32).reshape(NUM_JOINTS, 3)
        self.name = "mean-pose"
        self.top_k = 1

    def predict(self, images: np.ndarray) -> dict[str, np.ndarray]:
        b = len(images)
        return {"scores": np.ones((b, 1), np.float32), "class_ids": np.full((b, 1), -1, np.int64),
                "poses_3d": np.broadcast_to(self.mean_3d, (b, 1, NUM_JOINTS, 3)).copy(),
                "poses_2d": np.broadcast_to(self.mean_2d, (b, 1, NUM_JOINTS, 2)).copy()}


#: MediaPipe BlazePose's 33 landmarks (its ``PoseLandmark`` order) -> the COCO-17
#: keypoint of the same body point. BlazePose's "left" is the person's left, as
#: COCO's and LSP's.
BLAZEPOSE_TO_COCO: dict[str, int] = {
    "nose": 0, "l_eye": 2, "r_eye": 5, "l_ear": 7, "r_ear": 8, "l_shoulder": 11, "r_shoulder": 12,
    "l_elbow": 13, "r_elbow": 14, "l_wrist": 15, "r_wrist": 16, "l_hip": 23, "r_hip": 24,
    "l_knee": 25, "r_knee": 26, "l_ankle": 27, "r_ankle": 28,
}


BLAZEPOSE_LANDMARKS = 33


_BLAZEPOSE_COCO_INDICES = np.array([BLAZEPOSE_TO_COCO[n] for n in COCO_KEYPOINTS], dtype=np.intp)


def blazepose_to_lsp(landmarks: np.ndarray) -> np.ndarray:
    """Map BlazePose landmarks to LSP-14.

    landmarks: (..., 33, 2) px. Returns (..., 14, 2) float32 px.

    The 12 limb joints map directly; BlazePose has neither neck nor head top,
    so they are derived as for COCO annotations (``sources.coco_to_lsp``, all
    points taken as seen): neck = the shoulder midpoint S; head top =
    F + u * max(0.6 |F - S|, 0.35 |l_shoulder - r_shoulder|), F the mean of
    both eyes and both ears and u the unit vector from S to F.
    """
    lm = np.asarray(landmarks, np.float64)
    if lm.shape[-2:] != (BLAZEPOSE_LANDMARKS, 2):
        raise ShapeError("landmarks", ("...", BLAZEPOSE_LANDMARKS, 2), lm.shape)
    coco = lm[..., _BLAZEPOSE_COCO_INDICES, :]
    flags = np.full(coco.shape[:-1] + (1,), 2.0)
    return coco_to_lsp(np.concatenate([coco, flags], axis=-1))[0]


class MediaPipePredictor:
    """Off-the-shelf MediaPipe BlazePose (a 2D baseline; needs ``requirements/mediapipe.txt``).

    Runs ``mp.solutions.pose.Pose(static_image_mode=True)`` on each crop and
    maps its landmarks by ``blazepose_to_lsp``. model_complexity 1 ("full")
    by default: it is the landmark model the mediapipe wheel carries, so the
    baseline runs offline; 2 ("heavy") is fetched from storage.googleapis.com
    on first use. Where it finds no person, it answers all 14 joints at the
    crop centre (so the crop is scored, not skipped) and counts the miss in
    ``no_detection``. T = 1; poses_3d are zeros (BlazePose's world landmarks
    are not the model's camera frame, and no 3D answer is evaluated on real
    photos), scores 1, class_ids -1.
    """

    def __init__(self, model_complexity: int = 1) -> None:
        try:
            import mediapipe as mp
        except ImportError as e:
            raise InvalidInputError("the MediaPipe baseline needs the mediapipe package, which lives in its "
                                    "own venv: see scripts/mediapipe_baseline.sh") from e
        self.pose = mp.solutions.pose.Pose(static_image_mode=True, model_complexity=model_complexity)
        self.name = "mediapipe-blazepose"
        self.top_k = 1
        self.no_detection = 0

    def predict(self, images: np.ndarray) -> dict[str, np.ndarray]:
        b, _, h, w = images.shape
        poses = np.empty((b, NUM_JOINTS, 2), np.float32)
        for i, image in enumerate(images):
            rgb = np.ascontiguousarray(np.clip(image, 0, 255).round().astype(np.uint8).transpose(1, 2, 0))
            found = self.pose.process(rgb).pose_landmarks
            if found is None:
                self.no_detection += 1
                poses[i] = (w / 2, h / 2)
                continue
            poses[i] = blazepose_to_lsp(np.array([(p.x * w, p.y * h) for p in found.landmark]))
        return {"scores": np.ones((b, 1), np.float32), "class_ids": np.full((b, 1), -1, np.int64),
                "poses_3d": np.zeros((b, 1, NUM_JOINTS, 3), np.float32), "poses_2d": poses[:, None]}
