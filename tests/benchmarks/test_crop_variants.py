import numpy as np
import pytest

from benchmarks.crop_variants import VariantPredictor
from shared.camera import apply_affine


class BrightestPixel:
    """A predictor whose 2D pose is the brightest pixel's centre, for every joint and hypothesis."""

    name, top_k = "brightest", 2

    def predict(self, images):
        b = len(images)
        flat = images.sum(axis=1).reshape(b, -1).argmax(axis=1)
        v, u = np.divmod(flat, images.shape[-1])
        pose = np.stack([u, v], axis=-1).astype(np.float32)
        return {"scores": np.ones((b, 2), np.float32), "class_ids": np.zeros((b, 2), np.int64),
                "poses_3d": np.zeros((b, 2, 14, 3), np.float32),
                "poses_2d": np.broadcast_to(pose[:, None, None], (b, 2, 14, 2)).copy()}


@pytest.mark.parametrize("variants", [((1.0, 0, 0),), ((0.8, 0, 0),), ((1.25, 5, -3),),
                                      ((0.9, 0, 0), (1.0, 8, -8))])
def test_each_variant_is_mapped_back_to_the_crop_frame(variants):
    # A bright Gaussian spot centred on pixel (70, 150): every warped variant finds it elsewhere, mapped
    # back it is where it was (to within a pixel of resampling); the other outputs are the base's.
    v, u = np.mgrid[0:220, 0:220]
    spot = 255.0 * np.exp(-((u - 70.0) ** 2 + (v - 150.0) ** 2) / (2 * 3.0 ** 2))
    images = np.broadcast_to(spot, (2, 3, 220, 220)).astype(np.float32)
    out = VariantPredictor(BrightestPixel(), variants).predict(images)
    assert out["poses_2d"].shape == (2, 2, 14, 2)
    np.testing.assert_allclose(out["poses_2d"], np.broadcast_to([70.0, 150.0], (2, 2, 14, 2)), atol=1.0)
    np.testing.assert_array_equal(out["class_ids"], 0)
