"""MVSNet-layout file I/O: PFM depth maps, camera files, view-selection files and images.

Conventions (see ``shared/docs/cds-mvsnet-spec.md`` section 1):

* PFM: header ``Pf`` (one channel) or ``PF`` (three), then ``W H``, then a scale whose sign gives the
  byte order (negative: little-endian); rows are stored bottom to top.
* Camera file: ``extrinsic`` and a 4x4 world-to-camera matrix, ``intrinsic`` and a 3x3 K, then a depth
  line ``depth_min depth_interval [num_depth [depth_max]]``.
* ``pair.txt``: number of views, then per view its id and a line ``n id score id score ...``.
* Images: RGB float32 ``value / 255``; resizing is OpenCV bilinear (half-pixel centres, no antialiasing).
"""

from __future__ import annotations

import json
import os
import tempfile
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

PathLike = str | os.PathLike[str]

__all__ = [
    "Cam",
    "base_depth_range",
    "depth_hypotheses",
    "load_image",
    "read_cam",
    "read_pair",
    "read_pfm",
    "resize_image",
    "write_cam",
    "write_pair",
    "write_pfm",
    "atomic_write_bytes",
    "atomic_write_json",
]


# ----------------------------------------------------------------------------------------------------------
# Atomic writes
# ----------------------------------------------------------------------------------------------------------


def atomic_write_bytes(path: PathLike, data: bytes) -> None:
    """Write ``data`` to ``path`` through a temporary file in the same directory and ``os.replace``;
    the file is readable by others (0644), as a plain write makes it (``mkstemp`` gives 0600)."""
    path = Path(path)
    directory = path.parent if str(path.parent) else Path(".")
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=directory)
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
        os.chmod(tmp, 0o644)
        os.replace(tmp, path)
    except BaseException:
        try:
            os.unlink(tmp)
        except FileNotFoundError:
            pass
        raise


def _atomic_write_text(path: PathLike, text: str) -> None:
    atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: PathLike, obj: object, indent: int = 2) -> None:
    """``obj`` as indented JSON with a final newline, written as :func:`atomic_write_bytes` does."""
    _atomic_write_text(path, json.dumps(obj, indent=indent) + "\n")


# ----------------------------------------------------------------------------------------------------------
# PFM
# ----------------------------------------------------------------------------------------------------------


def read_pfm(path: PathLike) -> np.ndarray:
    """Read a PFM file: float32 ``H x W`` (``Pf``) or ``H x W x 3`` (``PF``), top row first."""
    path = Path(path)
    raw = path.read_bytes()
    pos = 0
    tokens: list[str] = []
    # Header: magic, width, height, scale; whitespace separated (normally one line each, "W H" together).
    # The binary data starts right after the single whitespace character that ends the scale token.
    while len(tokens) < 4:
        while pos < len(raw) and raw[pos : pos + 1].isspace():
            pos += 1
        if pos < len(raw) and raw[pos : pos + 1] == b"#" and tokens:
            # Comment lines (non-standard, but some writers emit them) run to the end of the line.
            while pos < len(raw) and raw[pos : pos + 1] != b"\n":
                pos += 1
            continue
        start = pos
        while pos < len(raw) and not raw[pos : pos + 1].isspace():
            pos += 1
        if start == pos:
            raise ValueError(f"{path}: truncated PFM header")
        tokens.append(raw[start:pos].decode("ascii", errors="replace"))
    if pos >= len(raw):
        raise ValueError(f"{path}: PFM file has no data after the header")
    # The single whitespace after the scale (a CRLF pair counts as one).
    pos += 2 if raw[pos : pos + 2] == b"\r\n" else 1
    magic = tokens[0]
    if magic == "PF":
        channels = 3
    elif magic == "Pf":
        channels = 1
    else:
        raise ValueError(f"{path}: not a PFM file (header {magic!r}, expected 'PF' or 'Pf')")
    try:
        width, height = int(tokens[1]), int(tokens[2])
    except ValueError as e:
        raise ValueError(f"{path}: bad PFM size {tokens[1]!r} {tokens[2]!r}") from e
    try:
        scale = float(tokens[3])
    except ValueError as e:
        raise ValueError(f"{path}: bad PFM scale {tokens[3]!r}") from e
    if width <= 0 or height <= 0:
        raise ValueError(f"{path}: bad PFM size {width}x{height}")
    if scale == 0.0:
        raise ValueError(f"{path}: PFM scale is 0 (byte order undefined)")
    dtype = np.dtype("<f4") if scale < 0 else np.dtype(">f4")
    count = width * height * channels
    need = count * 4
    if len(raw) - pos < need:
        raise ValueError(f"{path}: PFM data truncated ({len(raw) - pos} bytes, need {need})")
    data = np.frombuffer(raw, dtype=dtype, count=count, offset=pos)
    shape = (height, width, 3) if channels == 3 else (height, width)
    arr = np.flipud(data.reshape(shape)).astype(np.float32)
    return np.ascontiguousarray(arr)


def write_pfm(path: PathLike, arr: np.ndarray) -> None:
    """Write a float image (``H x W``, ``H x W x 1`` or ``H x W x 3``) as little-endian PFM, atomically."""
    a = np.asarray(arr)
    if a.ndim == 3 and a.shape[2] == 1:
        a = a[:, :, 0]
    if a.ndim == 2:
        magic = "Pf"
    elif a.ndim == 3 and a.shape[2] == 3:
        magic = "PF"
    else:
        raise ValueError(f"{path}: PFM holds HxW or HxWx3 arrays, got shape {a.shape}")
    height, width = a.shape[:2]
    header = f"{magic}\n{width} {height}\n-1\n".encode("ascii")
    body = np.ascontiguousarray(np.flipud(a).astype("<f4")).tobytes()
    atomic_write_bytes(path, header + body)


# ----------------------------------------------------------------------------------------------------------
# Cameras
# ----------------------------------------------------------------------------------------------------------


@dataclass
class Cam:
    """One MVSNet camera file. ``extrinsic`` maps world points to camera coordinates."""

    extrinsic: np.ndarray
    intrinsic: np.ndarray
    depth_min: float | None = None
    depth_interval: float | None = None
    num_depth: int | None = None
    depth_max: float | None = None

    def __post_init__(self) -> None:
        self.extrinsic = np.asarray(self.extrinsic, dtype=np.float64).reshape(4, 4)
        self.intrinsic = np.asarray(self.intrinsic, dtype=np.float64).reshape(3, 3)


def _numbers(path: Path, lineno: int, line: str) -> list[float]:
    out: list[float] = []
    for tok in line.split():
        try:
            out.append(float(tok))
        except ValueError as e:
            raise ValueError(f"{path}:{lineno}: expected numbers, got {tok!r} in {line.strip()!r}") from e
    return out


def read_cam(path: PathLike) -> Cam:
    """Read an MVSNet camera file; tolerant of blank lines and of 2, 3 or 4 fields on the depth line.

    Errors are ``ValueError`` naming the file and the (1-based) line.
    """
    path = Path(path)
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    # Non-blank lines with their 1-based numbers.
    entries = [(i + 1, ln) for i, ln in enumerate(lines) if ln.strip()]
    idx = 0

    def expect_keyword(word: str) -> None:
        nonlocal idx
        if idx >= len(entries):
            raise ValueError(f"{path}:{len(lines) + 1}: missing {word!r} section")
        lineno, ln = entries[idx]
        if ln.strip().lower() != word:
            raise ValueError(f"{path}:{lineno}: expected {word!r}, got {ln.strip()!r}")
        idx += 1

    def matrix(n_rows: int, n_cols: int, what: str) -> np.ndarray:
        nonlocal idx
        values: list[float] = []
        first = entries[idx][0] if idx < len(entries) else len(lines) + 1
        while len(values) < n_rows * n_cols:
            if idx >= len(entries):
                raise ValueError(
                    f"{path}:{len(lines) + 1}: {what} matrix (from line {first}) ends after "
                    f"{len(values)} of {n_rows * n_cols} numbers"
                )
            lineno, ln = entries[idx]
            nums = _numbers(path, lineno, ln)
            if len(values) + len(nums) > n_rows * n_cols:
                raise ValueError(f"{path}:{lineno}: too many numbers for the {n_rows}x{n_cols} {what} matrix")
            values.extend(nums)
            idx += 1
        return np.array(values, dtype=np.float64).reshape(n_rows, n_cols)

    expect_keyword("extrinsic")
    extrinsic = matrix(4, 4, "extrinsic")
    expect_keyword("intrinsic")
    intrinsic = matrix(3, 3, "intrinsic")

    cam = Cam(extrinsic=extrinsic, intrinsic=intrinsic)
    if idx < len(entries):
        lineno, ln = entries[idx]
        nums = _numbers(path, lineno, ln)
        if len(nums) not in (2, 3, 4):
            raise ValueError(
                f"{path}:{lineno}: depth line needs 2-4 fields "
                f"(depth_min depth_interval [num_depth [depth_max]]), got {len(nums)}: {ln.strip()!r}"
            )
        cam.depth_min = nums[0]
        cam.depth_interval = nums[1]
        if len(nums) >= 3:
            if nums[2] != int(nums[2]) or nums[2] <= 0:
                raise ValueError(f"{path}:{lineno}: num_depth must be a positive integer, got {nums[2]!r}")
            cam.num_depth = int(nums[2])
        if len(nums) == 4:
            cam.depth_max = nums[3]
    return cam


def _fmt(x: float) -> str:
    """Shortest text that reads back as the same float64."""
    v = float(x)
    if v.is_integer() and abs(v) < 1e15:
        return str(int(v))
    return repr(v)


def write_cam(path: PathLike, cam: Cam) -> None:
    """Write a camera file in the MVSNet layout (atomically). Numbers round-trip exactly."""
    e = np.asarray(cam.extrinsic, dtype=np.float64).reshape(4, 4)
    k = np.asarray(cam.intrinsic, dtype=np.float64).reshape(3, 3)
    out = ["extrinsic"]
    out += [" ".join(_fmt(v) for v in row) for row in e]
    out += ["", "intrinsic"]
    out += [" ".join(_fmt(v) for v in row) for row in k]
    fields: list[str] = []
    if cam.depth_min is not None:
        if cam.depth_interval is None:
            raise ValueError(f"{path}: depth_min without depth_interval cannot be written")
        fields = [_fmt(cam.depth_min), _fmt(cam.depth_interval)]
        if cam.num_depth is not None:
            fields.append(str(int(cam.num_depth)))
            if cam.depth_max is not None:
                fields.append(_fmt(cam.depth_max))
        elif cam.depth_max is not None:
            raise ValueError(f"{path}: depth_max without num_depth cannot be written")
    elif cam.depth_interval is not None or cam.num_depth is not None or cam.depth_max is not None:
        raise ValueError(f"{path}: depth fields without depth_min cannot be written")
    if fields:
        out += ["", " ".join(fields)]
    _atomic_write_text(path, "\n".join(out) + "\n")


def base_depth_range(
    cam: Cam, numdepth: int = 192, interval_scale: float = 1.0, use_depth_max_field: bool = False
) -> tuple[float, float, float]:
    """``(depth_min, interval, depth_max)`` of the ``numdepth`` base hypotheses ``depth_min + k * interval``.

    Per the spec: with a 3+-field depth line ``depth_max = depth_min + int(num_depth) * depth_interval``
    and ``interval = (depth_max - depth_min) / numdepth``; with 2 fields the file's interval is used. Then
    ``interval *= interval_scale`` and ``depth_max`` is the last hypothesis ``depth_min + (numdepth - 1) *
    interval`` as :func:`depth_hypotheses` computes it in float32. ``use_depth_max_field=True`` takes the
    file's ``depth_max`` from a 4th field instead (not what the published pipeline does).
    """
    if cam.depth_min is None or cam.depth_interval is None:
        raise ValueError("camera has no depth line (depth_min depth_interval ...)")
    if numdepth < 1:
        raise ValueError(f"numdepth must be >= 1, got {numdepth}")
    depth_min = float(cam.depth_min)
    interval = float(cam.depth_interval)
    if cam.num_depth is not None:
        if use_depth_max_field and cam.depth_max is not None:
            depth_max = float(cam.depth_max)
        else:
            depth_max = depth_min + int(cam.num_depth) * interval
        interval = (depth_max - depth_min) / numdepth
    interval *= interval_scale
    depth_max = float(depth_hypotheses(depth_min, interval, numdepth)[-1])
    return depth_min, interval, depth_max


def depth_hypotheses(depth_min: float, interval: float, numdepth: int = 192) -> np.ndarray:
    """The float32 base hypotheses ``depth_min + k * interval``, ``k = 0..numdepth-1``.

    Computed as the published pipeline does (a float32 ``arange``: the step is rounded through float32
    first), which reproduces the golden fixture's ``depth_values`` bit for bit (e.g. ``425 2.5`` with
    ``interval_scale`` 1.06 ends at 931.1488, not 931.15).
    """
    stop = depth_min + interval * (numdepth - 0.5)
    values = np.arange(depth_min, stop, interval, dtype=np.float32)
    if values.shape[0] != numdepth:  # cannot happen for finite positive intervals; be explicit anyway
        values = np.float32(depth_min) + np.arange(numdepth, dtype=np.float32) * np.float32(interval)
    return values


# ----------------------------------------------------------------------------------------------------------
# View selection
# ----------------------------------------------------------------------------------------------------------


def read_pair(path: PathLike) -> list[tuple[int, list[tuple[int, float]]]]:
    """Read ``pair.txt``: ``[(ref_id, [(src_id, score), ...]), ...]`` in file order.

    Source lines may omit the scores (``n id id ...``; scores then read as 0.0). A view listed among its
    own sources is dropped. Blank lines are ignored.
    """
    path = Path(path)
    lines = path.read_text(encoding="utf-8", errors="replace").splitlines()
    entries = [(i + 1, ln.strip()) for i, ln in enumerate(lines) if ln.strip()]
    if not entries:
        raise ValueError(f"{path}:1: empty pair file")
    lineno, ln = entries[0]
    toks = ln.split()
    if len(toks) != 1 or not _is_int(toks[0]):
        raise ValueError(f"{path}:{lineno}: expected the number of views, got {ln!r}")
    n_views = int(toks[0])
    if len(entries) < 1 + 2 * n_views:
        end = entries[-1][0] + 1
        raise ValueError(f"{path}:{end}: file ends after {(len(entries) - 1) // 2} of {n_views} views")
    out: list[tuple[int, list[tuple[int, float]]]] = []
    for v in range(n_views):
        lineno, ln = entries[1 + 2 * v]
        toks = ln.split()
        if len(toks) != 1 or not _is_int(toks[0]):
            raise ValueError(f"{path}:{lineno}: expected a view id, got {ln!r}")
        ref = int(toks[0])
        lineno, ln = entries[2 + 2 * v]
        toks = ln.split()
        if not toks or not _is_int(toks[0]):
            raise ValueError(f"{path}:{lineno}: expected 'n id score ...', got {ln!r}")
        n = int(toks[0])
        rest = toks[1:]
        if len(rest) == 2 * n:
            ids, scores = rest[0::2], rest[1::2]
        elif len(rest) == n:
            ids, scores = rest, ["0"] * n
        else:
            raise ValueError(
                f"{path}:{lineno}: view {ref} lists {n} sources but has {len(rest)} fields after the count"
            )
        srcs: list[tuple[int, float]] = []
        for sid, sc in zip(ids, scores, strict=True):
            if not _is_int(sid):
                raise ValueError(f"{path}:{lineno}: bad source id {sid!r}")
            try:
                score = float(sc)
            except ValueError as e:
                raise ValueError(f"{path}:{lineno}: bad score {sc!r}") from e
            if int(sid) != ref:
                srcs.append((int(sid), score))
        out.append((ref, srcs))
    return out


def _is_int(tok: str) -> bool:
    try:
        int(tok)
    except ValueError:
        return False
    return True


def write_pair(path: PathLike, pairs: Sequence[tuple[int, Sequence[tuple[int, float]]]]) -> None:
    """Write ``pair.txt`` (atomically); scores are written so they read back exactly."""
    out = [str(len(pairs))]
    for ref, srcs in pairs:
        out.append(str(int(ref)))
        fields = [str(len(srcs))]
        for sid, score in srcs:
            fields += [str(int(sid)), repr(float(score))]
        out.append(" ".join(fields))
    _atomic_write_text(path, "\n".join(out) + "\n")


# ----------------------------------------------------------------------------------------------------------
# Images
# ----------------------------------------------------------------------------------------------------------


def load_image(path: PathLike) -> np.ndarray:
    """Decode an image with OpenCV as float32 RGB ``H x W x 3`` in ``[0, 1]`` (``value / 255``).

    Grey images are replicated to three channels and alpha is dropped (``cv2.IMREAD_COLOR``).
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such image")
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ValueError(f"{path}: OpenCV cannot decode this image")
    img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    return img.astype(np.float32) / np.float32(255.0)


def resize_image(img: np.ndarray, w: int, h: int) -> np.ndarray:
    """Bilinear resize to ``w x h`` (OpenCV ``INTER_LINEAR``: half-pixel centres, no antialiasing)."""
    a = np.ascontiguousarray(img, dtype=np.float32)
    if a.shape[1] == w and a.shape[0] == h:
        return a.copy()
    return cv2.resize(a, (int(w), int(h)), interpolation=cv2.INTER_LINEAR)
