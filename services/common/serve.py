"""One way to start either HTTP service under uvicorn (the ``mocap-*`` console scripts)."""

from __future__ import annotations

import argparse


def serve(app: str, port: int, argv: list[str] | None = None, prog: str | None = None) -> int:
    """Run the ASGI app at ``module:attribute`` under uvicorn until it is stopped.

    Options: ``--host`` (default 127.0.0.1), ``--port`` (default ``port``),
    ``--workers`` and ``--log-level``; settings come from the environment.
    """
    import uvicorn  # the services' extra, not the core's

    parser = argparse.ArgumentParser(prog=prog, description=f"serve {app} with uvicorn")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=port)
    parser.add_argument("--workers", type=int, default=1)
    parser.add_argument("--log-level", default="info")
    args = parser.parse_args(argv)
    uvicorn.run(app, host=args.host, port=args.port, workers=args.workers, log_level=args.log_level)
    return 0
