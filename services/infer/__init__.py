"""The inference service: a FastAPI app over one onnxruntime session (see app.py)."""

__version__ = "0.1.0"
