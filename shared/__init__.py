"""Core library of the MoCap-guided synthesis system (Rogez & Schmid, NIPS 2016).

Pure numpy / scipy / OpenCV: no Redis, HTTP or torch. One module per domain
noun; the services under ``services/`` are thin shells over it.
"""

__version__ = "0.1.0"
