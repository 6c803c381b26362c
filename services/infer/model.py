"""The pose-class model behind one onnxruntime session, and the glue around it.

``load_model`` reads and checks the artifact (``shared.modelcard``) and opens
the one serving session. ``estimate_upload`` is the whole request pipeline
on bytes: decode and validate (``shared.imaging``), letterbox to 220, run the
graph, map the 2D poses back into the uploaded image. ``render_estimate``
draws an answer for people. Nothing here knows about HTTP.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass

import cv2
import numpy as np
import onnxruntime as ort

from services.common.onnx_model import open_session, session_options
from shared.camera import CROP_SIZE
from shared.errors import InvalidInputError
from services.infer.decoding import decode_upload
from shared.imaging import crop_points_to_image, letterbox_image
from shared.jpeg_scan import scan_completeness
from shared.modelcard import INPUT_NAME, OUTPUT_NAMES
from shared.render import draw_pose_3d, draw_skeleton, tile_images


class PoseModel:
    """One onnxruntime session and its model card.

    ``predict`` is safe to call from several threads at once (onnxruntime
    sessions are).
    """

    def __init__(self, session: ort.InferenceSession, card: dict) -> None:
        self.session = session
        self.card = card
        self.top_k: int = int(card["top_k"])

    def predict(self, images: np.ndarray) -> dict[str, np.ndarray]:
        """Run the graph on a batch.

        images: (B, 3, 220, 220) float32, RGB, 0..255. Returns the four
        contract outputs by name: scores (B, T), class_ids (B, T), poses_3d
        (B, T, 14, 3) mm, poses_2d (B, T, 14, 2) px in the 220 frame.
        """
        return dict(zip(OUTPUT_NAMES, self.session.run(OUTPUT_NAMES, {INPUT_NAME: images})))

    def check_k(self, k: int) -> None:
        """Raise InvalidInputError unless 1 <= k <= top_k (the hypotheses the graph gives)."""
        if not 1 <= k <= self.top_k:
            raise InvalidInputError(f"k = {k} is outside 1..{self.top_k}, the hypotheses this model gives",
                                    name="k", top_k=self.top_k)


def load_model(model_dir: str | os.PathLike, intra_op_threads: int = 0, inter_op_threads: int = 1,
               execution_mode: str = "sequential", allow_spinning: bool = False) -> PoseModel:
    """Check the card against the graph, open the serving session (``session_options``) and warm it up.

    Raises shared.errors.ModelCardError when the artifact is missing or does
    not match its card.
    """
    card, session = open_session(model_dir, session_options(intra_op_threads, inter_op_threads, execution_mode,
                                                            allow_spinning))
    model = PoseModel(session, card)
    # The first run allocates and plans, and the JPEG check compiles; do both now rather than in the
    # first request.
    model.predict(np.zeros((1, 3, CROP_SIZE, CROP_SIZE), np.float32))
    scan_completeness(cv2.imencode(".jpg", np.zeros((16, 16, 3), np.uint8))[1].tobytes())
    return model


@dataclass(frozen=True)
class Estimate:
    """The k best hypotheses for one uploaded image.

    image: (h, w, 3) uint8 BGR, as decoded (the display frame, maybe at a
    reduced size; ``services.infer.decoding``). size: (W, H) of the upload's
    display frame (None: the image's own size). scores: (k,) float32 softmax
    probabilities, descending. class_ids: (k,) int64 (-1 for a regression
    head). poses_3d: (k, 14, 3) float32 mm, camera frame, torso-centred.
    poses_2d: (k, 14, 2) float64 px in the uploaded image's display frame.
    decode_ms, model_ms: time spent decoding and in the graph.
    """

    image: np.ndarray
    scores: np.ndarray
    class_ids: np.ndarray
    poses_3d: np.ndarray
    poses_2d: np.ndarray
    decode_ms: float
    model_ms: float
    size: tuple[int, int] | None = None

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) of the uploaded image's display frame in px."""
        return self.size or (int(self.image.shape[1]), int(self.image.shape[0]))


def estimate_image(model: PoseModel, image: np.ndarray, k: int, pad: float = 1.0) -> tuple[dict, float]:
    """The k best hypotheses for one (H, W, 3) uint8 BGR person crop.

    The crop is letterboxed (``shared.imaging.letterbox_image``) with ``pad``.
    Returns ({scores (k,), class_ids (k,), poses_3d (k, 14, 3) mm, poses_2d
    (k, 14, 2) px in the image frame}, model time in ms).
    Raises InvalidInputError when k is not in 1..top_k.
    """
    model.check_k(k)
    return _run_graph(model, image, k, pad)


def _run_graph(model: PoseModel, image: np.ndarray, k: int, pad: float) -> tuple[dict, float]:
    """``estimate_image`` for a k already checked against the model."""
    crop, affine = letterbox_image(image, pad)
    # One call: BGR -> RGB, HWC -> CHW, uint8 -> float32 0..255, batch axis.
    batch = cv2.dnn.blobFromImage(crop, swapRB=True)
    start = time.perf_counter()
    out = model.predict(batch)
    model_ms = (time.perf_counter() - start) * 1e3
    return {
        "scores": out["scores"][0, :k],
        "class_ids": out["class_ids"][0, :k],
        "poses_3d": out["poses_3d"][0, :k],
        "poses_2d": crop_points_to_image(out["poses_2d"][0, :k], affine),
    }, model_ms


def estimate_upload(model: PoseModel, data: bytes, content_type: str | None, *, k: int, pad: float,
                    max_pixels: int, min_side: int, max_png_pixels: int | None = None,
                    decode_side: int = 1 << 30) -> Estimate:
    """Decode and validate uploaded bytes, then run the graph as ``estimate_image`` does.

    k must be in 1..top_k: the caller checks it once (``PoseModel.check_k``),
    before the upload is read. The limits and the decode are those of
    ``services.infer.decoding.decode_upload`` (max_png_pixels None: max_pixels;
    the default decode_side never reduces). 2D answers are in the full-size
    display frame. Raises shared.errors.ImageDecodeError for a refused upload.
    """
    start = time.perf_counter()
    decoded = decode_upload(data, content_type, max_pixels=max_pixels, min_side=min_side,
                            max_png_pixels=max_png_pixels or max_pixels, decode_side=decode_side)
    decode_ms = (time.perf_counter() - start) * 1e3
    result, model_ms = _run_graph(model, decoded.image, k, pad)
    result["poses_2d"] = decoded.to_full_frame(result["poses_2d"])
    return Estimate(image=decoded.image, size=decoded.size, decode_ms=decode_ms, model_ms=model_ms, **result)


#: Widest image part of a rendered estimate (px).
MAX_RENDER_WIDTH = 1600


def render_estimate(estimate: Estimate, hypotheses: int = 3, view_px: int = 160,
                    min_height: int = 330) -> np.ndarray:
    """A picture of an answer: the top-1 2D skeleton on the image, beside 3D views.

    The right-hand panel shows the best ``hypotheses`` 3D poses, each from
    the front (as the camera sees it) and from the side. The image is scaled
    to the panel's height (at least ``min_height``). Returns (H, W, 3) uint8 BGR.
    """
    n = min(hypotheses, len(estimate.scores))
    views = []
    for rank in range(n):
        label = f"#{rank + 1} p={float(estimate.scores[rank]):.2f}"
        views.append(draw_pose_3d(estimate.poses_3d[rank], view_px, 0.0, label=label))
        views.append(draw_pose_3d(estimate.poses_3d[rank], view_px, 90.0, label=f"#{rank + 1} side"))
    sheet = tile_images(views, columns=2)
    height = max(sheet.shape[0], min_height)
    width, image_height = estimate.image_size
    # Scale to the panel's height, but never wider than MAX_RENDER_WIDTH: a
    # 65535x8 strip is a valid upload and must not become a gigapixel PNG.
    scale = min(height / image_height, MAX_RENDER_WIDTH / width)
    size = (max(1, round(width * scale)), max(1, round(image_height * scale)))
    shown = cv2.resize(estimate.image, size, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    # Pixel centres sit at integers, so a resize by s maps x to (x + 0.5) * s - 0.5.
    drawn = draw_skeleton(shown, (estimate.poses_2d[0] + 0.5) * scale - 0.5,
                          thickness=max(2, round(height / 160)))
    overlay = np.full((height, drawn.shape[1], 3), 255, np.uint8)
    overlay[:min(height, drawn.shape[0])] = drawn[:height]
    panel = np.full((height, sheet.shape[1], 3), 255, np.uint8)
    panel[:sheet.shape[0]] = sheet
    return np.hstack([overlay, panel])
