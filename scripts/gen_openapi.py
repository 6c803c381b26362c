"""Write the OpenAPI documents of both APIs to openapi/*.json (``make openapi``).

    python -m scripts.gen_openapi           # (re)write openapi/infer.json and openapi/synth.json
    python -m scripts.gen_openapi --check   # exit 1, naming the files, when they drift from the code

The apps are imported, not started: neither a model nor Redis is needed. The
files are JSON with sorted keys, an indent of 2 and a trailing newline, so
that a diff shows what changed; tests/test_openapi.py fails when they drift.
"""

from __future__ import annotations

import argparse
import importlib
import json
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

OPENAPI_DIR = REPO / "openapi"
#: document name -> "module:attribute" of its FastAPI app.
APPS = {"infer": "services.infer.app:app", "synth": "services.synth.api:app"}


def render_openapi(target: str) -> str:
    """The OpenAPI document of the app at ``module:attribute``, as the committed text."""
    module, attribute = target.split(":")
    app = getattr(importlib.import_module(module), attribute)
    return json.dumps(app.openapi(), indent=2, sort_keys=True, ensure_ascii=False) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--check", action="store_true", help="only compare; exit 1 on drift")
    args = parser.parse_args(argv)
    drifted = []
    for name, target in APPS.items():
        path = OPENAPI_DIR / f"{name}.json"
        text = render_openapi(target)
        if args.check:
            if not path.is_file() or path.read_text() != text:
                drifted.append(path)
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)
            print(f"wrote {path.relative_to(REPO)}")
    for path in drifted:
        print(f"{path.relative_to(REPO)} drifts from the code: run python -m scripts.gen_openapi", file=sys.stderr)
    return 1 if drifted else 0


if __name__ == "__main__":
    sys.exit(main())
