"""Domain errors raised by the core library.

Services map these to HTTP problem details in exactly one place each; the core
never imports a web framework. Every error carries structured fields so that a
caller can report *what* was wrong, not only that something was.
"""

from __future__ import annotations


class PoseError(Exception):
    """Base class of every error the core raises on purpose."""

    def __init__(self, message: str, **fields: object) -> None:
        super().__init__(message)
        self.message = message
        self.fields = fields

    def __str__(self) -> str:
        return self.message


class InvalidInputError(PoseError, ValueError):
    """An argument or a record has a value the method cannot use (NaN, range)."""


class ShapeError(InvalidInputError):
    """An array has the wrong shape."""

    def __init__(self, name: str, expected: tuple | str, actual: tuple) -> None:
        super().__init__(
            f"{name}: expected shape {expected}, got {tuple(actual)}",
            name=name, expected=str(expected), actual=list(actual),
        )


class UnknownJointError(InvalidInputError):
    """A source skeleton has joints that no mapping table covers."""


class EmptyPoolError(InvalidInputError):
    """A 2D pool or a pose library has no usable entry."""


class DataSourceError(PoseError):
    """A file or folder is missing, unreadable, or not in the expected format."""

    def __init__(self, path: str, reason: str) -> None:
        super().__init__(f"{path}: {reason}", path=str(path), reason=reason)


class PathOutsideRootError(InvalidInputError):
    """A user-supplied path resolves outside the configured root."""


class ImageDecodeError(InvalidInputError):
    """Bytes that should be an image cannot be decoded, or the image is degenerate."""


class ModelCardError(PoseError):
    """A model card (model.json) does not match its ONNX graph, or is malformed."""
