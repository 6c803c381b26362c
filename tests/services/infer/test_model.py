"""services.infer.model in process: the session wrapper, the pipeline on bytes, the picture."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest

from scripts.fixture_model import example_crop, make_params
from services.infer.model import estimate_image, estimate_upload, load_model, render_estimate
from shared.errors import ImageDecodeError, InvalidInputError
from tests.services.infer.support import encode

PARAMS = make_params()


@pytest.fixture(scope="module")
def model(model_dir: Path):
    return load_model(model_dir, intra_op_threads=1)


def test_predict_batch_shapes_and_order(model) -> None:
    batch = np.zeros((2, 3, 220, 220), np.float32)
    batch[0, 0], batch[1, 2] = 255, 255  # red, blue
    out = model.predict(batch)
    assert list(out) == ["scores", "class_ids", "poses_3d", "poses_2d"]
    assert out["scores"].shape == (2, 20) and out["class_ids"].dtype == np.int64
    assert out["poses_3d"].shape == (2, 20, 14, 3) and out["poses_2d"].shape == (2, 20, 14, 2)
    assert out["class_ids"][:, 0].tolist() == [0, 2]
    assert (np.diff(out["scores"], axis=1) <= 0).all()


def test_estimate_image_maps_2d_back_to_the_image(model) -> None:
    image = cv2.resize(example_crop(), (300, 150))
    result, model_ms = estimate_image(model, image, k=3, pad=1.4)
    assert model_ms >= 0 and result["scores"].shape == (3,)
    expected = (PARAMS["poses_2d"][result["class_ids"]] - 110.0) * 420 / 220 + [150, 75]
    np.testing.assert_allclose(result["poses_2d"], expected, atol=1e-3)
    np.testing.assert_array_equal(result["poses_3d"], PARAMS["poses_3d"][result["class_ids"]])


@pytest.mark.parametrize("k", [0, 21])
def test_estimate_image_refuses_k_outside_the_model(model, k: int) -> None:
    with pytest.raises(InvalidInputError, match="outside 1..20"):
        estimate_image(model, example_crop(), k=k)


def test_estimate_upload_decodes_then_estimates(model) -> None:
    estimate = estimate_upload(model, encode(example_crop(160, 240)), "image/png", k=2, pad=1.0,
                               max_pixels=10**6, min_side=8)
    assert estimate.image_size == (160, 240)
    assert estimate.decode_ms >= 0 and estimate.model_ms >= 0
    with pytest.raises(ImageDecodeError):
        estimate_upload(model, b"nope", "image/png", k=2, pad=1.0, max_pixels=10**6, min_side=8)


@pytest.mark.parametrize(("k", "shape"), [
    # 3 hypotheses x (front, side) views of 160 px, 2 columns with 2 px gaps: 488 x 326;
    # the 160x240 image is scaled to the panel height: 325 px wide.
    (5, (488, 325 + 326, 3)),
    # One hypothesis: a 164 px panel, raised to the minimum height of 330 (image 220 px wide).
    (1, (330, 220 + 326, 3)),
])
def test_render_estimate_layout(model, k: int, shape: tuple) -> None:
    estimate = estimate_upload(model, encode(example_crop(160, 240)), None, k=k, pad=1.0,
                               max_pixels=10**6, min_side=8)
    picture = render_estimate(estimate)
    assert picture.shape == shape and picture.dtype == np.uint8
    # The right-hand panel is not blank: skeletons were drawn.
    assert (picture[:, -326:] != 255).any()


def test_session_options_hold_the_settings() -> None:
    import onnxruntime as ort

    from services.common.onnx_model import session_options

    options = session_options(intra_op_threads=3, inter_op_threads=2, execution_mode="parallel")
    assert (options.intra_op_num_threads, options.inter_op_num_threads) == (3, 2)
    assert options.execution_mode == ort.ExecutionMode.ORT_PARALLEL
    assert options.get_session_config_entry("session.intra_op.allow_spinning") == "0"
    spinning = session_options(allow_spinning=True)
    assert spinning.get_session_config_entry("session.intra_op.allow_spinning") == "1"
    assert spinning.execution_mode == ort.ExecutionMode.ORT_SEQUENTIAL
    with pytest.raises(ValueError, match="execution_mode"):
        session_options(execution_mode="fastest")


def test_a_parallel_session_answers_as_a_sequential_one(model, model_dir: Path) -> None:
    parallel = load_model(model_dir, intra_op_threads=1, inter_op_threads=2, execution_mode="parallel",
                          allow_spinning=True)
    batch = np.random.default_rng(0).uniform(0, 255, (3, 3, 220, 220)).astype(np.float32)
    for name, value in model.predict(batch).items():
        np.testing.assert_allclose(parallel.predict(batch)[name], value, rtol=1e-6)
