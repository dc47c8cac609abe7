"""The paper's published weights from Python: :func:`get_models`, and where fetched sets live.

``get_models("both_dtu_blended")`` runs the ``cdsmvs-run models get`` this wheel installed (no torch,
no checkout): the checkpoint downloaded, checked against its pinned SHA-256 and turned into a model
set in ``$XDG_DATA_HOME/cdsmvs/models/NAME`` (default ``~/.local/share/cdsmvs/models/NAME``), which
``Engine("both_dtu_blended")`` then finds by name.
"""

from __future__ import annotations

import os
import shutil
import subprocess
from pathlib import Path

from ._errors import Error, InvalidOptionError
from ._install import _files


class FetchError(Error, OSError):
    """A published set that could not be fetched (network, server, checksum, output folder); the
    message is the command's, saying what and what to do."""

    def __str__(self) -> str:
        return str(self.args[0]) if self.args else ""


def fetched_root() -> str | None:
    """Where fetched sets live: ``$XDG_DATA_HOME/cdsmvs/models`` (when absolute), else
    ``$HOME/.local/share/cdsmvs/models``; ``None`` when neither variable gives a folder."""
    xdg = os.environ.get("XDG_DATA_HOME", "")
    if xdg and os.path.isabs(xdg):
        return os.path.join(xdg, "cdsmvs", "models")
    home = os.environ.get("HOME", "")
    if home and os.path.isabs(home):
        return os.path.join(home, ".local", "share", "cdsmvs", "models")
    return None


def _command() -> Path:
    """The ``cdsmvs-run`` this package installed (from its record), else the one on PATH."""
    for f in _files():
        if f.parts[-2:] == ("bin", "cdsmvs-run"):
            p = Path(str(f.locate())).resolve()
            if p.is_file():
                return p
    found = shutil.which("cdsmvs-run")
    if found:
        return Path(found)
    raise FetchError(
        "cdsmvs-run is not installed beside this module (a plain `pip install ./bindings/python` has "
        "neither it nor the default models): install the wheel of `make wheel` (docs/install.md)"
    )


def get_models(name: str, base_url: str | None = None, dir: str | os.PathLike[str] | None = None) -> Path:
    """Fetch the published set ``name`` (``both_dtu_blended``, ``dtu_only``,
    ``fine_tuning_on_blended``) and return its folder; a set already there and right is returned
    without a download. ``base_url``: where ``pretrained/NAME/FILE`` lives (``https://``,
    ``http://``, ``file://``; default the authors' repository); ``dir``: put it in ``dir/NAME``."""
    args = [str(_command()), "models", "get", str(name), "-q"]
    if base_url is not None:
        args += ["--base-url", str(base_url)]
    if dir is not None:
        args += ["--dir", os.fspath(dir)]
    r = subprocess.run(args, capture_output=True, text=True)
    if r.returncode != 0:
        msg = r.stderr.strip().removeprefix("error: ")
        if "unknown published model" in msg or "base URL" in msg:
            raise InvalidOptionError(msg)
        raise FetchError(msg)
    return Path(r.stdout.strip().splitlines()[-1])
