"""Prometheus metrics of one HTTP app: its own registry and one ASGI middleware that counts answers.

For a service prefix ``p`` (``infer``, ``synth_http``) the middleware keeps
``p_requests_total`` (method, route, status), ``p_errors_total`` (route,
status; status >= 400) and the histogram ``p_request_duration_seconds``
(route). The route is the matched path template (``/synthesize/{job_id}``),
or ``unmatched``. The registry also holds the process and Python collectors,
and the service adds its own metrics to it (``HttpMetrics.registry``).
"""

from __future__ import annotations

import time

from prometheus_client import (CONTENT_TYPE_LATEST, CollectorRegistry, Counter, GCCollector, Histogram,
                               PlatformCollector, ProcessCollector, generate_latest)
from starlette.responses import Response
from starlette.types import ASGIApp, Message, Receive, Scope, Send

#: prometheus_client's default latency buckets (s).
DEFAULT_BUCKETS = (0.005, 0.01, 0.025, 0.05, 0.075, 0.1, 0.25, 0.5, 0.75, 1.0, 2.5, 5.0, 7.5, 10.0)


class HttpMetrics:
    """The request counters and latency histogram of one app, in a registry of its own."""

    def __init__(self, prefix: str, buckets: tuple[float, ...] = DEFAULT_BUCKETS) -> None:
        self.registry = CollectorRegistry()
        for collector in (ProcessCollector, PlatformCollector, GCCollector):
            collector(registry=self.registry)
        self.requests = Counter(f"{prefix}_requests", "HTTP requests answered, by method, route and status.",
                                ["method", "route", "status"], registry=self.registry)
        self.errors = Counter(f"{prefix}_errors", "Error answers (status >= 400), by route and status.",
                              ["route", "status"], registry=self.registry)
        self.latency = Histogram(f"{prefix}_request_duration_seconds", "Time to answer a request, by route.",
                                 ["route"], registry=self.registry, buckets=buckets)

    def observe(self, method: str, route: str, status: int, seconds: float) -> None:
        """Count one answer."""
        self.requests.labels(method, route, str(status)).inc()
        self.latency.labels(route).observe(seconds)
        if status >= 400:
            self.errors.labels(route, str(status)).inc()

    def response(self) -> Response:
        """The registry in the Prometheus text format."""
        return Response(generate_latest(self.registry), media_type=CONTENT_TYPE_LATEST)


class MetricsMiddleware:
    """Pure ASGI middleware counting every HTTP answer and its latency into ``metrics``."""

    def __init__(self, app: ASGIApp, metrics: HttpMetrics) -> None:
        self.app, self.metrics = app, metrics

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        start = time.perf_counter()
        status = 500

        async def send_counting(message: Message) -> None:
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_counting)
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")
            self.metrics.observe(scope["method"], route, status, time.perf_counter() - start)
