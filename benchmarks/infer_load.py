"""Load benchmark of the inference API against MediaPipe BlazePose, in one run on the same crops.

    python -m benchmarks.infer_load --lsp ../shared/data/lspet --include-ids recipes/default/val_ids.json \\
        --model-dir models/default [--model-dir var/model-int8] --out docs/benchmarks/infer_load.txt
    python -m benchmarks.infer_load --url http://127.0.0.1:8000          # a running server, no MediaPipe

The crops are real person crops: ``--crops`` photos drawn (seeded) from the
LSP-format folder ``--lsp`` (the ``--include-ids`` ones), cropped to 220x220
as ``services.train eval`` crops them and saved as JPEG (quality 90).
Without ``--lsp`` it uses one synthetic crop, on which BlazePose finds no
person, so its row is then left out.

For each ``--model-dir`` it starts the served entry point,
``python -m services.infer`` (its settings from the environment, plus
``--server-env NAME=VALUE``), on a free loopback port, and runs each level
of ``--concurrency``: that many client threads, each with its own keep-alive
connection (``http.client``, the bodies built beforehand), posting the crops in turn for ``--duration`` seconds after a
warm-up. Latencies are end to end, as the clients see them. MediaPipe runs
in-process in its own venv (``--mediapipe-python``, made by
``scripts/mediapipe_baseline.sh``; ``benchmarks.mediapipe_speed``), one image
at a time, on the same JPEGs. It prints a table (p50, p90, p99, requests/s,
errors), the ratio of each model's p50 at concurrency 1 to BlazePose's p50,
the targets (ratio <= 0.25; >= 100 requests/s at concurrency 8 with no
errors), the CPU time per request of the server's processes and of the
clients while each level ran (what the cores would allow, were nothing else
running) and whether they hold, the command, commit, date, CPU and load
average; ``--out`` writes the same text to a file.
"""

from __future__ import annotations

import argparse
import http.client
import importlib.util
import json
import os
import platform
import shlex
import subprocess
import sys
import tempfile
import threading
import time
from contextlib import nullcontext
from pathlib import Path
from urllib.parse import urlsplit

import cv2
import httpx
import numpy as np

from scripts.processes import free_port, http_server, tree_cpu_seconds

REPO = Path(__file__).resolve().parents[1]
TARGET_RATIO_AT_1 = 0.25
TARGET_RPS_AT_8 = 100.0
MEDIAPIPE_PYTHON = REPO / ".venv-mediapipe" / "bin" / "python"


def make_crop_jpeg(size: int = 220, seed: int = 0) -> bytes:
    """A size x size JPEG (quality 90) with smooth shading and edges, like a photo crop."""
    rng = np.random.default_rng(seed)
    small = rng.integers(0, 256, (size // 20, size // 20, 3), dtype=np.uint8)
    image = cv2.resize(small, (size, size), interpolation=cv2.INTER_CUBIC)
    cv2.ellipse(image, (size // 2, size // 2), (size // 6, size // 3), 0, 0, 360, (40, 40, 200), -1, cv2.LINE_AA)
    image = cv2.add(image, rng.integers(0, 12, image.shape, dtype=np.uint8))  # sensor-like noise
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 90])
    assert ok
    return buf.tobytes()


def photo_crop_jpegs(lsp: Path, include_ids: Path | None, count: int, seed: int = 0) -> list[bytes]:
    """``count`` 220x220 person crops of LSP-format photos (``services.train.quantize.calibration_crops``), as JPEG."""
    from services.train.quantize import calibration_crops
    from shared.sources import read_id_list

    ids = read_id_list(include_ids) if include_ids is not None else None
    crops = calibration_crops(lsp, count, seed, include_ids=ids)
    jpegs = []
    for crop in crops:  # (3, 220, 220) float RGB -> (220, 220, 3) uint8 BGR
        bgr = np.ascontiguousarray(crop.transpose(1, 2, 0)[:, :, ::-1]).astype(np.uint8)
        ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 90])
        assert ok
        jpegs.append(buf.tobytes())
    return jpegs


def served(model_dir: Path, server_env: dict[str, str]):
    """``python -m services.infer`` over model_dir on a free port (a context manager yielding its base URL
    and process)."""
    port = free_port()
    args = [sys.executable, "-m", "services.infer", "--port", str(port), "--log-level", "warning",
            "--no-access-log"]
    return http_server(args, port, {"INFER_MODEL_DIR": str(model_dir), **server_env}, "/readyz",
                       timeout_s=180.0, log=Path(os.devnull))


BOUNDARY = "infer-load-boundary-7d1f"
MULTIPART_HEADERS = {"Content-Type": f"multipart/form-data; boundary={BOUNDARY}"}


def multipart_body(jpeg: bytes) -> bytes:
    """The multipart/form-data body of one upload (field ``image``), built once per crop so that the
    clients, which share the machine with the server, spend as little CPU as they can."""
    head = (f"--{BOUNDARY}\r\nContent-Disposition: form-data; name=\"image\"; filename=\"crop.jpg\"\r\n"
            "Content-Type: image/jpeg\r\n\r\n").encode()
    return head + jpeg + f"\r\n--{BOUNDARY}--\r\n".encode()


def percentiles(latencies_ms: list[float]) -> dict:
    """p50, p90 and p99 of latencies in ms (NaN when there are none)."""
    values = np.percentile(latencies_ms, [50, 90, 99]) if latencies_ms else (float("nan"),) * 3
    return {f"p{q}_ms": round(float(v), 2) for q, v in zip((50, 90, 99), values)}


def run_level(base: str, jpegs: list[bytes], concurrency: int, duration_s: float, warmup_s: float,
              server_pid: int | None = None) -> dict:
    """Run one level of concurrency; return its statistics (latencies in ms).

    With ``server_pid`` it also reports the CPU time per request of the
    server's processes and of the clients (this process) while it ran.
    """
    latencies: list[list[float]] = [[] for _ in range(concurrency)]
    errors = [0] * concurrency
    start_at = time.perf_counter() + warmup_s
    stop_at = start_at + duration_s

    bodies = [multipart_body(jpeg) for jpeg in jpegs]
    url = urlsplit(base)

    def client(i: int) -> None:
        n = i  # each client starts at another crop
        conn = http.client.HTTPConnection(url.hostname, url.port, timeout=30.0)
        while (now := time.perf_counter()) < stop_at:
            body = bodies[n % len(bodies)]
            n += 1
            try:
                conn.request("POST", "/estimate", body, MULTIPART_HEADERS)
                response = conn.getresponse()
                response.read()
                ok = response.status == 200
            except (OSError, http.client.HTTPException):
                ok = False
                conn.close()  # the next request opens a new connection
            if now >= start_at:  # requests begun during the warm-up are not counted
                latencies[i].append((time.perf_counter() - now) * 1e3)
                errors[i] += not ok
        conn.close()

    workers = [threading.Thread(target=client, args=(i,)) for i in range(concurrency)]
    for w in workers:
        w.start()
    time.sleep(max(0.0, start_at - time.perf_counter()))
    cpu_at_start = (tree_cpu_seconds(server_pid) if server_pid else 0.0, time.process_time())
    for w in workers:
        w.join()
    cpu_at_end = (tree_cpu_seconds(server_pid) if server_pid else 0.0, time.process_time())
    lat = [x for per_client in latencies for x in per_client]
    result = {"concurrency": concurrency, "requests": len(lat), "errors": int(sum(errors)),
              "requests_per_s": round(len(lat) / duration_s, 1), **percentiles(lat)}
    if server_pid and lat:
        result["server_cpu_ms"] = round((cpu_at_end[0] - cpu_at_start[0]) * 1e3 / len(lat), 2)
        result["client_cpu_ms"] = round((cpu_at_end[1] - cpu_at_start[1]) * 1e3 / len(lat), 2)
    return result


def run_mediapipe(python: Path, jpegs: list[bytes], duration_s: float, warmup_s: float) -> dict:
    """``benchmarks.mediapipe_speed`` in MediaPipe's venv on the same JPEGs; its JSON answer."""
    with tempfile.TemporaryDirectory() as tmp:
        for i, jpeg in enumerate(jpegs):
            (Path(tmp) / f"{i:04d}.jpg").write_bytes(jpeg)
        done = subprocess.run([str(python), "-m", "benchmarks.mediapipe_speed", tmp, "--duration", str(duration_s),
                               "--warmup", str(warmup_s)], cwd=REPO, capture_output=True, text=True,
                              timeout=duration_s + warmup_s + 300)
    if done.returncode != 0:
        raise SystemExit(f"benchmarks.mediapipe_speed failed ({done.returncode}):\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def machine() -> dict:
    """The commit, the date, the CPU and the load average, for the header of the table."""
    def git(*args: str) -> str:
        return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True).stdout.strip()

    cpu = platform.processor() or platform.machine()
    try:
        names = [line.split(":", 1)[1].strip() for line in Path("/proc/cpuinfo").read_text().splitlines()
                 if line.startswith("model name")]
        cpu = names[0] if names else cpu
    except OSError:
        pass
    dirty = bool(git("status", "--porcelain", "--untracked-files=no"))
    # The server runs on this python: whether uvicorn finds its C parser and loop here.
    fast = {name: importlib.util.find_spec(name) is not None for name in ("httptools", "uvloop")}
    return {"commit": git("rev-parse", "--short=12", "HEAD") + ("+changes" if dirty else ""),
            "date": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()), "cpu": cpu, "cpus": os.cpu_count(),
            "load_average": [round(x, 2) for x in os.getloadavg()], "python": platform.python_version(),
            "uvicorn_extras": fast}


def format_table(rows: list[dict]) -> str:
    """One line per row: what ran, the concurrency, requests, errors, requests/s and the percentiles."""
    head = ("what", "concurrency", "requests", "errors", "req/s", "p50 ms", "p90 ms", "p99 ms", "server cpu",
            "client cpu")
    keys = ("what", "concurrency", "requests", "errors", "requests_per_s", "p50_ms", "p90_ms", "p99_ms",
            "server_cpu_ms", "client_cpu_ms")
    width = max(len(r["what"]) for r in rows) if rows else 4
    lines = ["  ".join([f"{head[0]:<{width}}", *(f"{h:>11}" for h in head[1:])])]
    lines += ["  ".join([f"{r['what']:<{width}}", *(f"{r.get(k, '-')!s:>11}" for k in keys[1:])]) for r in rows]
    return "\n".join(lines)


def judge(results: dict[str, list[dict]], mediapipe: dict | None) -> dict:
    """Per model: its p50 at concurrency 1 over BlazePose's p50, and whether the targets hold."""
    verdicts = {}
    for model, levels in results.items():
        by_c = {r["concurrency"]: r for r in levels}
        verdict: dict = {}
        if 1 in by_c and mediapipe is not None:
            verdict["ratio_p50_at_1"] = round(by_c[1]["p50_ms"] / mediapipe["p50_ms"], 3)
            verdict["ratio_holds"] = verdict["ratio_p50_at_1"] <= TARGET_RATIO_AT_1 and by_c[1]["errors"] == 0
        if 8 in by_c and "server_cpu_ms" in by_c[8]:
            # What the CPU time per request allows on the machine's cores were nothing else running.
            per_request = by_c[8]["server_cpu_ms"] + by_c[8]["client_cpu_ms"]
            verdict["cpu_ms_per_request_at_8"] = round(per_request, 2)
            verdict["requests_per_s_the_cpu_allows"] = round((os.cpu_count() or 1) * 1e3 / per_request, 1)
        if 8 in by_c:
            verdict["rps_at_8_holds"] = by_c[8]["requests_per_s"] >= TARGET_RPS_AT_8 and by_c[8]["errors"] == 0
        verdicts[model] = verdict
    return verdicts


def report(args: argparse.Namespace, argv: list[str], info: dict, crops: str, results: dict[str, list[dict]],
           cards: dict[str, dict], mediapipe: dict | None) -> str:
    """The text the benchmark prints (and writes to ``--out``): header, table, ratios, one JSON line."""
    rows = [{"what": f"{model} HTTP", **r} for model, levels in results.items() for r in levels]
    if mediapipe is not None:
        rows.append({"what": "mediapipe BlazePose in-process", "concurrency": 1, "requests": mediapipe["runs"],
                     "errors": 0, "requests_per_s": mediapipe["runs_per_s"],
                     **{k: mediapipe[k] for k in ("p50_ms", "p90_ms", "p99_ms")}})
    verdicts = judge(results, mediapipe)
    lines = [f"command: {shlex.join(['python', '-m', 'benchmarks.infer_load', *argv])}",
             f"commit {info['commit']}, {info['date']}, {info['cpu']}, {info['cpus']} CPUs, "
             f"load average at the start {info['load_average']}, at the end "
             f"{[round(x, 2) for x in os.getloadavg()]}",
             f"crops: {crops}; {args.duration:g} s per level after {args.warmup:g} s of warm-up; "
             f"server settings: {args.server_env or 'the INFER_* defaults'}; uvicorn's httptools and uvloop "
             f"installed: {info['uvicorn_extras']}"]
    lines += [f"{model}: {card.get('id')} {card.get('version')}" + (
        f" ({card['derived']['step']} of {card['derived']['from_version']})" if "derived" in card else "")
        for model, card in cards.items()]
    lines.append(format_table(rows))
    if mediapipe is not None:
        lines.append(f"BlazePose (mediapipe {mediapipe['mediapipe']}, model_complexity "
                     f"{mediapipe['model_complexity']}) found no person in {mediapipe['no_person']} of its "
                     f"{mediapipe['runs']} runs")
    for model, verdict in verdicts.items():
        if "ratio_p50_at_1" in verdict:
            lines.append(f"{model}: p50 at concurrency 1 / BlazePose p50 = {verdict['ratio_p50_at_1']} "
                         f"(target <= {TARGET_RATIO_AT_1}: {'holds' if verdict['ratio_holds'] else 'misses'})")
        if "rps_at_8_holds" in verdict:
            lines.append(f"{model}: concurrency 8 target >= {TARGET_RPS_AT_8:g} requests/s with no errors: "
                         f"{'holds' if verdict['rps_at_8_holds'] else 'misses'}")
        if "cpu_ms_per_request_at_8" in verdict:
            lines.append(f"{model}: {verdict['cpu_ms_per_request_at_8']} CPU ms per request at concurrency 8 "
                         f"(server and clients): at most {verdict['requests_per_s_the_cpu_allows']} requests/s "
                         f"on {os.cpu_count()} otherwise idle cores")
    lines.append(json.dumps({**info, "crops": crops, "duration_s": args.duration, "results": results,
                             "mediapipe": mediapipe, "verdicts": verdicts,
                             "models": {m: {"id": c.get("id"), "version": c.get("version")} for m, c in cards.items()}}))
    return "\n".join(lines)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    where = parser.add_mutually_exclusive_group()
    where.add_argument("--url", help="benchmark a running server instead of starting one (no MediaPipe row)")
    where.add_argument("--model-dir", type=Path, action="append",
                       help="a model folder to serve (repeat to compare several in one run; default models/default)")
    parser.add_argument("--lsp", type=Path, help="an LSP-format folder whose photos give the crops")
    parser.add_argument("--include-ids", type=Path, help="JSON id list: draw the crops from these photos only")
    parser.add_argument("--crops", type=int, default=64, help="how many photo crops (default 64)")
    parser.add_argument("--concurrency", default="1,8", help="comma-separated client counts (default 1,8)")
    parser.add_argument("--duration", type=float, default=10.0, help="seconds per level (default 10, at most 120)")
    parser.add_argument("--warmup", type=float, default=1.0, help="seconds before counting (default 1)")
    parser.add_argument("--server-env", action="append", default=[], metavar="NAME=VALUE",
                        help="an INFER_* setting of the served entry point, e.g. INFER_WORKERS=2")
    parser.add_argument("--mediapipe-python", type=Path, default=MEDIAPIPE_PYTHON,
                        help="the python of MediaPipe's venv (scripts/mediapipe_baseline.sh makes it)")
    parser.add_argument("--no-mediapipe", action="store_true", help="leave BlazePose out")
    parser.add_argument("--out", type=Path, help="also write the report here")
    return parser


def main(argv: list[str] | None = None) -> None:
    argv = sys.argv[1:] if argv is None else argv
    parser = build_parser()
    args = parser.parse_args(argv)
    levels = [int(c) for c in args.concurrency.split(",")]
    if not all(1 <= c <= 64 for c in levels) or not 0 < args.duration <= 120:
        parser.error("concurrency must be in 1..64 and duration in (0, 120] s")
    if any("=" not in kv for kv in args.server_env):
        parser.error("--server-env takes NAME=VALUE")
    server_env = dict(kv.split("=", 1) for kv in args.server_env)
    info = machine()
    if args.lsp is not None:
        jpegs = photo_crop_jpegs(args.lsp, args.include_ids, args.crops)
        crops = f"{len(jpegs)} 220x220 JPEG crops of {args.lsp.name} photos" + (
            f" ({args.include_ids.name})" if args.include_ids else "")
    else:
        jpegs, crops = [make_crop_jpeg()], "one synthetic 220x220 JPEG (no person: no BlazePose row)"
    mediapipe = None
    if args.lsp is not None and args.url is None and not args.no_mediapipe:
        if not args.mediapipe_python.is_file():
            parser.error(f"no {args.mediapipe_python}: run scripts/mediapipe_baseline.sh or pass --no-mediapipe")
        mediapipe = run_mediapipe(args.mediapipe_python, jpegs, args.duration, args.warmup)
    results, cards = {}, {}
    targets = [(args.url, None)] if args.url else [(None, m) for m in (args.model_dir or [REPO / "models/default"])]
    for url, model_dir in targets:
        name = url or os.path.relpath(model_dir, REPO)
        with (nullcontext((url, None)) if url else served(model_dir, server_env)) as (base, proc):
            cards[name] = httpx.get(base + "/model", timeout=10).json()
            pid = proc.pid if proc is not None else None
            results[name] = [run_level(base, jpegs, c, args.duration, args.warmup, pid) for c in levels]
    text = report(args, argv, info, crops, results, cards, mediapipe)
    print(text)
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(text + "\n")


if __name__ == "__main__":
    main()
