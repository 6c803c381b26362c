"""``mocap-synth-api`` (or ``python -m services.synth``): serve the synthesis job API (settings: ``SYNTH_*``).

The workers are ``mocap-synth-worker``; ``mocap-synth`` synthesizes locally without Redis.
"""

from __future__ import annotations

import sys

from services.common.serve import serve


def main(argv: list[str] | None = None) -> int:
    return serve("services.synth.api:app", 8001, argv, prog="mocap-synth-api")


if __name__ == "__main__":
    sys.exit(main())
