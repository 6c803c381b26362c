"""The answer schemas of the inference API and the one function that writes an answer.

Field order is the DESIGN order. ``EXAMPLE_ESTIMATE`` is a real answer of the
test fixture model, shown in the OpenAPI document.
"""

from __future__ import annotations

from typing import Annotated, Any, Literal

from pydantic import BaseModel, Field

from services.infer.model import Estimate
from shared.skeleton import JOINTS, NUM_JOINTS

UNITS = {"pose_3d": "mm, camera frame, torso-centred", "pose_2d": "px, input image"}

Point3 = Annotated[list[float], Field(min_length=3, max_length=3)]
Point2 = Annotated[list[float], Field(min_length=2, max_length=2)]


class ModelInfo(BaseModel):
    id: str
    version: str
    num_classes: int = Field(description="K, the number of pose classes.")


class Hypothesis(BaseModel):
    rank: int = Field(ge=1, description="1 for the best hypothesis.")
    class_id: int = Field(description="The pose class (-1 for a regression head).")
    score: float = Field(ge=0.0, le=1.0, description=(
        "The hypothesis's share of the k: a softmax over the hypotheses. A lifted model (card `lifting`) ranks by "
        "the class probability and the lifting network's expected error (card `answer.scores`); otherwise it is "
        "the class's softmax probability."))
    pose_3d: list[Point3] = Field(min_length=NUM_JOINTS, max_length=NUM_JOINTS, description=(
        "14 joints (x, y, z) in mm, camera frame, torso-centred. A lifted model lifts the image's 2D pose to 3D "
        "under this hypothesis's pose class (its camera-oriented mean pose), so the k hypotheses differ where "
        "the 2D leaves the 3D open; the default's top-1 is the score-weighted mean of all of them, and its "
        "segment lengths are the training MoCap's. Otherwise the class mean moved onto the 2D pose (card "
        "`answer.pose_3d`)."))
    pose_2d: list[Point2] = Field(min_length=NUM_JOINTS, max_length=NUM_JOINTS, description=(
        "14 joints (u, v) in px of the uploaded image, in its display frame: a JPEG's EXIF Orientation applied, "
        "as browsers show it. A lifted model answers each hypothesis's own weak-perspective projection of its "
        "pose_3d, fitted to the image's 2D pose; the top-1 answers that 2D pose itself (card `answer.pose_2d`)."))


class Units(BaseModel):
    pose_3d: Literal["mm, camera frame, torso-centred"]
    pose_2d: Literal["px, input image"]


class TimingMs(BaseModel):
    decode: float = Field(description="Validating and decoding the image.")
    model: float = Field(description="The onnxruntime graph.")
    total: float = Field(description="From the start of the request to the answer, upload included.")


class EstimateResponse(BaseModel):
    model: ModelInfo
    joints: list[str] = Field(min_length=NUM_JOINTS, max_length=NUM_JOINTS, description="LSP-14 joint order.")
    image_size: list[int] = Field(min_length=2, max_length=2, description="[width, height] in px of the "
                                  "display frame (EXIF Orientation applied), the frame of pose_2d.")
    hypotheses: list[Hypothesis] = Field(description="Sorted by score, best first.")
    units: Units
    timing_ms: TimingMs


class Status(BaseModel):
    status: str


# A real answer (k=2) of the test fixture model to its example_crop() as PNG
# (scripts/fixture_model.py); tests/services/infer/test_app.py reproduces it.
EXAMPLE_ESTIMATE: dict[str, Any] = {
    "model": {"id": "fixture-mean-colour", "version": "0.0.1", "num_classes": 20},
    "joints": list(JOINTS),
    "image_size": [160, 240],
    "hypotheses": [
        {"rank": 1, "class_id": 14, "score": 0.11923523247241974,
         "pose_3d": [
             [-55.736, 1081.159, 59.784], [-133.526, 616.218, 168.766], [-22.959, 245.333, 79.597],
             [85.288, 252.473, -121.192], [110.534, 678.297, -157.994], [31.296, 1064.957, -49.972],
             [-212.214, 243.78, 180.099], [-140.421, -1.51, 181.364], [-72.427, -278.655, 142.04],
             [10.097, -219.152, -100.445], [142.99, 45.917, -156.169], [104.307, 288.168, -244.265],
             [31.952, -304.733, -47.273], [18.41, -476.762, -27.185],
         ],
         "pose_2d": [
             [73.92, 237.945], [65.433, 187.224], [77.495, 146.764], [89.304, 147.543],
             [92.058, 193.996], [83.414, 236.177], [56.849, 146.594], [64.681, 119.835],
             [72.099, 89.601], [81.102, 96.093], [95.599, 125.009], [91.379, 151.436],
             [83.486, 86.756], [82.008, 67.99],
         ]},
        {"rank": 2, "class_id": 12, "score": 0.09137716889381409,
         "pose_3d": [
             [-81.28, 1064.798, 16.968], [-63.42, 580.558, 11.1], [-81.927, 233.565, 0.78],
             [79.589, 223.946, 1.068], [6.993, 586.501, 70.922], [168.507, 1106.825, 35.906],
             [-208.457, 280.601, -97.673], [-289.392, -14.483, -77.353], [-184.621, -241.394, -57.774],
             [186.958, -216.118, 55.926], [256.211, 20.551, 116.678], [278.239, 293.462, -11.252],
             [-14.925, -303.126, -3.985], [-16.004, -600.028, -71.569],
         ],
         "pose_2d": [
             [71.133, 236.16], [73.082, 183.334], [71.062, 145.48], [88.682, 144.431],
             [80.763, 183.982], [98.383, 240.745], [57.259, 150.611], [48.43, 118.42],
             [59.86, 93.666], [100.395, 96.424], [107.95, 122.242], [110.353, 152.014],
             [78.372, 86.932], [78.254, 54.542],
         ]},
    ],
    "units": UNITS,
    "timing_ms": {"decode": 1.43, "model": 0.833, "total": 5.476},
}


def estimate_body(estimate: Estimate, card: dict, total_ms: float) -> dict[str, Any]:
    """The DESIGN answer of one estimate (3D rounded to 0.001 mm, 2D to 0.001 px)."""
    poses_3d = estimate.poses_3d.astype(float).round(3).tolist()
    poses_2d = estimate.poses_2d.round(3).tolist()
    hypotheses = [
        {"rank": rank, "class_id": int(class_id), "score": float(score),
         "pose_3d": poses_3d[rank - 1], "pose_2d": poses_2d[rank - 1]}
        for rank, (class_id, score) in enumerate(zip(estimate.class_ids.tolist(), estimate.scores.tolist()), 1)
    ]
    return {
        "model": {"id": card["id"], "version": card["version"], "num_classes": card["num_classes"]},
        "joints": list(card["joints"]),
        "image_size": list(estimate.image_size),
        "hypotheses": hypotheses,
        "units": UNITS,
        "timing_ms": {"decode": round(estimate.decode_ms, 3), "model": round(estimate.model_ms, 3),
                      "total": round(total_ms, 3)},
    }
