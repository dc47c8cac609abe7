"""The exceptions of `cdsmvs_engine`: each carries the engine's message unchanged as ``str(e)``.

Their bases let a caller catch them the usual Python way: bad options and bad scene or model data
are :class:`ValueError`, files that cannot be read or written are :class:`OSError`, ONNX Runtime
failures are :class:`RuntimeError`; :class:`Error` catches them all.
"""

from __future__ import annotations


class Error(Exception):
    """Base class of every error the engine raises."""


class InvalidOptionError(Error, ValueError):
    """An option out of its range. ``option`` names it, ``value`` is what was given."""

    option: str | None = None
    value: str | None = None


class InvalidDataError(Error, ValueError):
    """Scene, camera, image or array data that cannot be used (``path``, ``line`` when a file's)."""

    path: str | None = None
    line: int | None = None


class ModelError(Error, ValueError):
    """A model folder that does not fit the engine (missing graph, wrong checksum, old export)."""


class FusionError(Error, ValueError):
    """Depth maps that cannot be fused as asked."""


class IoError(Error, OSError):
    """A file or folder that could not be read or written. ``filename`` names it and ``errno`` is
    the system's error number when there is one; ``str(e)`` is the engine's message."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


class OnnxRuntimeError(Error, RuntimeError):
    """ONNX Runtime could not be loaded, or a graph call failed."""


class OutOfMemoryError(Error, MemoryError):
    """An allocation the options imply failed, or would exceed the memory limit."""


__all__ = [
    "Error",
    "FusionError",
    "InvalidDataError",
    "InvalidOptionError",
    "IoError",
    "ModelError",
    "OnnxRuntimeError",
    "OutOfMemoryError",
]
