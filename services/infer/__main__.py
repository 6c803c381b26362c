"""``mocap-infer`` (or ``python -m services.infer``): serve the inference API (settings: ``INFER_*``)."""

from __future__ import annotations

import sys

from services.common.serve import serve


def main(argv: list[str] | None = None) -> int:
    return serve("services.infer.app:app", 8000, argv, prog="mocap-infer")


if __name__ == "__main__":
    sys.exit(main())
