"""Core library of the MoCap-guided synthesis system (Rogez & Schmid, NIPS 2016).

Pure numpy / scipy / OpenCV / numba: no Redis, HTTP, ONNX or torch. One module
per domain noun; the services under ``services/`` are thin shells over it.
``__version__`` is the project's one version: pyproject.toml reads it, the
package metadata carries it, and both HTTP services report it.
"""

__version__ = "0.1.0"
