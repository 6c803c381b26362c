"""Admission of uploads: bounds on the bytes being received and the pixels being decoded at once.

Two budgets, kept on the event loop (no lock is needed: every change happens
there):

- ``INFER_MAX_UPLOAD_BYTES_IN_FLIGHT``: a request reserves its declared
  Content-Length (or ``INFER_MAX_UPLOAD_BYTES`` when it declares none) before
  its body is read, until it is answered;
- ``INFER_MAX_DECODE_PIXELS_IN_FLIGHT``: once read, a request reserves the
  pixels its decode will produce (the header's width x height, divided by
  the JPEG reduction squared), until it is answered.

A request that does not fit is answered at once with 503 ``busy`` and
``Retry-After``, before any work is done for it; a request always fits when
nothing else holds the budget, so one upload at the limits still works.
"""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from services.common.problems import RequestProblem

RETRY_AFTER_S = 1


class Budget:
    """A non-blocking weighted semaphore: ``hold(amount)`` or 503 busy."""

    def __init__(self, name: str, limit: int, setting: str) -> None:
        self.name, self.limit, self.setting = name, limit, setting
        self.used = 0

    @contextmanager
    def hold(self, amount: int) -> Iterator[None]:
        if self.used and self.used + amount > self.limit:
            raise RequestProblem("busy", f"the server is busy: {self.used} {self.name} in flight, the bound is "
                                         f"{self.limit} ({self.setting}); retry in {RETRY_AFTER_S} s",
                                 headers={"Retry-After": str(RETRY_AFTER_S)}, budget=self.name,
                                 limit=self.limit)
        self.used += amount
        try:
            yield
        finally:
            self.used -= amount


class Admission:
    """The app's two budgets (``app.state.admission``)."""

    def __init__(self, max_bytes_in_flight: int, max_pixels_in_flight: int) -> None:
        self.bytes = Budget("upload bytes", max_bytes_in_flight, "INFER_MAX_UPLOAD_BYTES_IN_FLIGHT")
        self.pixels = Budget("decode pixels", max_pixels_in_flight, "INFER_MAX_DECODE_PIXELS_IN_FLIGHT")
