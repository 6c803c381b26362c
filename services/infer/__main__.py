"""``mocap-infer`` (or ``python -m services.infer``): serve the inference API (settings: ``INFER_*``).

The number of server processes is ``INFER_WORKERS`` (by default one per CPU
core; ``--workers`` overrides it); each opens its own onnxruntime session
with ``INFER_INTRA_OP_THREADS`` threads, by default the CPU cores shared out
among the workers, so one each (``config.Settings``).
"""

from __future__ import annotations

import sys

from services.common.serve import serve
from services.infer.config import Settings


def main(argv: list[str] | None = None) -> int:
    return serve("services.infer.app:app", 8000, argv, prog="mocap-infer", workers=Settings().worker_count(),
                 workers_env="INFER_WORKERS")


if __name__ == "__main__":
    sys.exit(main())
