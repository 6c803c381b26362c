"""The inference service: a FastAPI app over one onnxruntime session (see app.py)."""
