"""What the services share: problem details, metrics, the app factory, settings and serving.

- ``problems``: one problem-details model, handler registry, slug style and type-URI scheme;
- ``metrics``: one Prometheus registry per app and one counting middleware;
- ``app``: one way to build a service's FastAPI app (version, lifespan, Settings, handlers, metrics);
- ``serve``: one way to run an app under uvicorn (the console scripts);
- ``cli``: the argument types the services' command lines share;
- ``onnx_model``: a model artifact opened under onnxruntime, checked against its card (infer, train).
"""
