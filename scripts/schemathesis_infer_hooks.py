"""Schemathesis hooks of scripts/schemathesis_infer.sh (loaded through SCHEMATHESIS_HOOKS).

Random bytes are never an image, so without help every upload schemathesis
makes is refused (4xx) and the 200 answers go unchecked. This hook mixes in
uploads of real PNG and JPEG images of random sizes and colours, so that the
success path of /estimate and /estimate/render is checked against the schema
too, under the random k and pad that schemathesis generates.
"""

from __future__ import annotations

import cv2
import numpy as np
import schemathesis
from hypothesis import strategies as st

UPLOAD_PATHS = ("/estimate", "/estimate/render")


def _image_bytes(width: int, height: int, bgr: tuple[int, int, int], ext: str) -> bytes:
    image = np.full((height, width, 3), bgr, np.uint8)
    cv2.circle(image, (width // 2, height // 3), max(1, min(width, height) // 6), (255 - bgr[0], 90, 40), -1)
    ok, buf = cv2.imencode(ext, image)
    assert ok
    return buf.tobytes()


REAL_UPLOADS = st.builds(
    lambda w, h, bgr, ext: {"image": _image_bytes(w, h, bgr, ext)},
    st.integers(1, 600), st.integers(1, 600),
    st.tuples(st.integers(0, 255), st.integers(0, 255), st.integers(0, 255)), st.sampled_from([".png", ".jpg"]),
)


@schemathesis.hook
def before_generate_body(context, strategy):
    if context.operation is not None and context.operation.path in UPLOAD_PATHS:
        return st.one_of(strategy, REAL_UPLOADS)
    return strategy
