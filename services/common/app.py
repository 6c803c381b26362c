"""One way to build either service's FastAPI app: version, Settings, problem handlers, metrics.

The Settings are read when the app starts (its lifespan), not when the module
is imported, so that importing an app (for its OpenAPI document, say) needs
no environment; a missing required variable stops the start-up. A test or a
script passes ready Settings instead. Routes reach them through
``app_settings``, the one dependency both services use.
"""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable, Iterable
from contextlib import AbstractAsyncContextManager, asynccontextmanager

from fastapi import APIRouter, FastAPI, Request
from pydantic_settings import BaseSettings

import shared
from services.common.metrics import HttpMetrics, MetricsMiddleware
from services.common.problems import Mapper, ProblemCatalog, install_problem_handlers

#: The one version both services report: the project's (``shared.__version__``, as in the package metadata).
VERSION = shared.__version__

Lifespan = Callable[[FastAPI], AbstractAsyncContextManager[None]]


async def app_settings(request: Request) -> BaseSettings:
    """The Settings of the app answering ``request`` (read at its start-up).

    ``async`` only so that FastAPI calls it on the event loop: a plain ``def``
    dependency costs a hop to the threadpool and back on every request."""
    return request.app.state.settings


def build_app(*, title: str, description: str, router: APIRouter, metrics: HttpMetrics,
              settings: BaseSettings | None, get_settings: Callable[[], BaseSettings], lifespan: Lifespan,
              catalog: ProblemCatalog, mappers: Iterable[tuple[type[Exception], Mapper]] = ()) -> FastAPI:
    """A service's app.

    settings: ready Settings, or None to take ``get_settings()`` at start-up.
    lifespan: the service's own start-up and shut-down, run once
    ``app.state.settings`` is set. metrics: the app's registry
    (``app.state.metrics``), counted by one MetricsMiddleware.
    """
    @asynccontextmanager
    async def run(app: FastAPI) -> AsyncIterator[None]:
        app.state.settings = settings or get_settings()
        async with lifespan(app):
            yield

    app = FastAPI(title=title, version=VERSION, description=description, lifespan=run)
    app.state.metrics = metrics
    install_problem_handlers(app, catalog, mappers)
    app.include_router(router)
    app.add_middleware(MetricsMiddleware, metrics=metrics)
    return app
