"""Where this package's installation put its default models.

The wheel installs the models as data files (``<prefix>/share/cdsmvs/models``, where ``<prefix>``
is the virtualenv, ``/usr/local``, ``~/.local`` for ``pip install --user``, ...) beside the
``cdsmvs-run`` command (``<prefix>/bin``); the folder is read from the installed distribution's
record, so it is found whatever the install scheme.
"""

from __future__ import annotations

import importlib.metadata
from pathlib import Path

DISTRIBUTION = "cdsmvs-engine"
MODELS_RECORD_SUFFIX = ("share", "cdsmvs", "models", "manifest.json")


def _files() -> list[importlib.metadata.PackagePath]:
    try:
        return list(importlib.metadata.distribution(DISTRIBUTION).files or [])
    except importlib.metadata.PackageNotFoundError:
        return []


def installed_models() -> list[str]:
    """Where this package installed its default models, as its record says (also when the folder
    was removed since, so that the engine's error names it); none when it was installed without
    them (``pip install ./bindings/python`` from a checkout)."""
    return [
        str(Path(str(f.locate())).parent.resolve())
        for f in _files()
        if tuple(f.parts[-len(MODELS_RECORD_SUFFIX) :]) == MODELS_RECORD_SUFFIX
    ]
