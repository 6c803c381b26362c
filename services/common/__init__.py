"""What both HTTP services share: problem details, metrics, the app factory, settings and serving.

- ``problems``: one problem-details model, handler registry, slug style and type-URI scheme;
- ``metrics``: one Prometheus registry per app and one counting middleware;
- ``app``: one way to build a service's FastAPI app (version, lifespan, Settings, handlers, metrics);
- ``serve``: one way to run an app under uvicorn (the console scripts).
"""
