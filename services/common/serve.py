"""One way to start either HTTP service under uvicorn (the ``mocap-*`` console scripts)."""

from __future__ import annotations

import argparse
import os


def serve(app: str, port: int, argv: list[str] | None = None, prog: str | None = None, workers: int = 1,
          workers_env: str | None = None) -> int:
    """Run the ASGI app at ``module:attribute`` under uvicorn until it is stopped.

    Options: ``--host`` (default 127.0.0.1), ``--port`` (default ``port``),
    ``--workers`` (default ``workers``: the service's setting),
    ``--log-level`` and ``--no-access-log``; settings come from the environment.
    ``workers_env``: the variable that tells the app how many workers there are
    (set to ``--workers``, so that each can take its share of the CPU cores).
    """
    import uvicorn  # the services' extra, not the core's

    parser = argparse.ArgumentParser(prog=prog, description=f"serve {app} with uvicorn")
    parser.add_argument("--host", default="127.0.0.1")
    parser.add_argument("--port", type=int, default=port)
    parser.add_argument("--workers", type=int, default=workers, help=f"server processes (default {workers})")
    parser.add_argument("--log-level", default="info")
    parser.add_argument("--no-access-log", dest="access_log", action="store_false",
                        help="leave out the line logged for each request")
    args = parser.parse_args(argv)
    if args.workers < 1:
        parser.error("--workers must be at least 1")
    if workers_env is not None:
        os.environ[workers_env] = str(args.workers)
    uvicorn.run(app, host=args.host, port=args.port, workers=args.workers, log_level=args.log_level,
                access_log=args.access_log)
    return 0
