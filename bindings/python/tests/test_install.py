"""The wheel of `make wheel` installed as a user installs it: into a fresh virtualenv outside the
checkout, used from a folder outside the checkout, with the checkout hidden.

The virtualenv gets what docker/install.sh (the Dockerfile's install steps) installs: the wheel
(module, `cdsmvs-run`, default models; ONNX Runtime and numpy from its requirements),
`dask[distributed]` and the pure-Python `cdsmvs` package (for `python -m cdsmvs.distributed`,
without its PyTorch requirements: the runner needs none).
Every command then runs in a private mount namespace where an empty folder is mounted over the
checkout (`unshare -rm`), so nothing in it can be read, `models/` and `.venv` included; the
depth maps must equal those of the checkout's own build. Without installed models the command
and `Engine()` must stop with the error that lists where they looked, none of it in the checkout.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import zipfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from conftest import DISP_THRESH, EXAMPLE, REPO, SIZE, VIEWS, CliRun, cdsmvs_run, read_pfm

DIST = REPO / "dist"
# What `make wheel` builds the wheel's command as: linked against glibc 2.28 (cargo zigbuild).
WHEEL_COMMAND = REPO / "target" / "wheel-command" / "x86_64-unknown-linux-gnu" / "release" / "cdsmvs-run"
GLIBC_FLOOR = (2, 28)
ESTIMATE = ["--views", str(VIEWS), "--size", f"{SIZE[0]}x{SIZE[1]}"]
# The store's comparison as in python/tests/test_distributed.py: one thread per task.
STORE = [*ESTIMATE, "--threads", "1"]


def the_wheel() -> Path:
    wheels = sorted(DIST.glob("cdsmvs_engine-*.whl"))
    if len(wheels) != 1:
        msg = f"expected one cdsmvs_engine wheel in {DIST}, found {len(wheels)}: run `make wheel`"
        if os.environ.get("CI") == "true" or wheels:
            pytest.fail(msg)
        pytest.skip(msg)
    return wheels[0]


def can_hide_checkout() -> str | None:
    """None when `unshare -rm` can mount over a folder here, else why not."""
    if shutil.which("unshare") is None:
        return "unshare (util-linux) is not installed"
    probe = subprocess.run(
        ["unshare", "-rm", "sh", "-c", 'mount --bind "$0" "$0"', "/tmp"], capture_output=True, text=True
    )
    return None if probe.returncode == 0 else f"unshare -rm cannot mount here: {probe.stderr.strip()}"


@dataclass
class Installed:
    root: Path  # the temporary folder holding everything below
    venv: Path
    work: Path  # the working directory of every command, outside the checkout
    scene: Path  # a copy of the example
    empty: Path  # mounted over the checkout
    install_s: float
    first_cloud_s: float = 0.0

    @property
    def bin(self) -> Path:
        return self.venv / "bin"

    def env(self) -> dict[str, str]:
        """A user's shell with the virtualenv activated: nothing of the checkout, no ORT_DYLIB_PATH."""
        env = {k: v for k, v in os.environ.items() if not k.startswith(("ORT_", "CDSMVS_", "PYTHON"))}
        env.pop("VIRTUAL_ENV", None)
        env["PATH"] = f"{self.bin}:/usr/local/bin:/usr/bin:/bin"
        env["VIRTUAL_ENV"] = str(self.venv)
        return env

    def run(self, cmd: list[str], log: str | None = None) -> subprocess.CompletedProcess[str]:
        """`cmd` from `work`, with the checkout hidden behind an empty folder (`log`: RUST_LOG)."""
        hide = ["unshare", "-rm", "sh", "-c", 'mount --bind "$0" "$1" && shift && exec "$@"']
        env = self.env()
        if log:
            env["RUST_LOG"] = log
        full = [*hide, str(self.empty), str(REPO), *cmd]
        return subprocess.run(full, cwd=self.work, env=env, capture_output=True, text=True, timeout=900)


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Installed:
    wheel = the_wheel()
    why = can_hide_checkout()
    if why:
        pytest.skip(f"cannot hide the checkout from the installed command: {why}")
    root = tmp_path_factory.mktemp("install").resolve()
    assert REPO not in root.parents, f"{root} is inside the checkout; run pytest with a --basetemp outside it"
    venv, work, empty = root / "venv", root / "work", root / "empty"
    work.mkdir()
    empty.mkdir()
    scene = work / "scene"
    shutil.copytree(EXAMPLE, scene)
    # The pure-Python runner, copied so the build leaves nothing in the checkout.
    runner = root / "cdsmvs-src"
    skip = shutil.ignore_patterns("__pycache__")
    shutil.copytree(REPO / "python" / "cdsmvs", runner / "cdsmvs", ignore=skip)
    shutil.copy(REPO / "python" / "pyproject.toml", runner / "pyproject.toml")
    base = os.path.realpath(getattr(sys, "_base_executable", sys.executable))
    assert REPO not in Path(base).parents, f"{base}: the base interpreter is inside the checkout"
    start = time.monotonic()
    subprocess.run([base, "-m", "venv", str(venv)], check=True, timeout=300)
    # The Dockerfile's install steps.
    install = ["sh", str(REPO / "docker" / "install.sh"), str(venv / "bin" / "python"), str(wheel)]
    subprocess.run([*install, str(runner)], check=True, cwd=root, timeout=1200)
    inst = Installed(root, venv, work, scene, empty, install_s=time.monotonic() - start)
    seen = inst.run(["ls", "-A", str(REPO)])
    assert seen.returncode == 0 and seen.stdout == "", f"the checkout is visible: {seen.stdout[:200]}"
    return inst


def installed_models(inst: Installed) -> Path:
    return inst.venv / "share" / "cdsmvs" / "models"


def test_wheel_holds_module_command_and_models():
    wheel = the_wheel()
    with zipfile.ZipFile(wheel) as z:
        names = set(z.namelist())
        meta = next(n for n in names if n.endswith(".dist-info/METADATA"))
        metadata = z.read(meta).decode()
        tags = z.read(meta.replace("METADATA", "WHEEL")).decode()
    data = next(n.split("/")[0] for n in names if n.split("/")[0].endswith(".data"))
    assert any(n.startswith("cdsmvs_engine/_native") and n.endswith(".so") for n in names)
    assert f"{data}/scripts/cdsmvs-run" in names
    manifest = json.loads((REPO / "models" / "manifest.json").read_text())
    for g in manifest["graphs"].values():
        assert f"{data}/data/share/cdsmvs/models/{g['file']}" in names, g["file"]
    assert "Requires-Dist: onnxruntime==1.31.1" in metadata
    tags_of = [line.split(": ", 1)[1] for line in tags.splitlines() if line.startswith("Tag: ")]
    # One wheel for CPython 3.9 and later, glibc 2.28 and later.
    assert tags_of == ["cp39-abi3-manylinux_2_28_x86_64"], tags_of
    assert "Requires-Python: >=3.9" in metadata


def test_installed_command_is_the_checkout_build(installed: Installed, tmp_path: Path):
    """The wheel's command is `cargo zigbuild --release`'s (glibc 2.28), less its line tables
    (objcopy --strip-debug); the tests below compare what it computes with `cargo build --release`'s."""
    stripped = tmp_path / "cdsmvs-run"
    subprocess.run(["objcopy", "--strip-debug", str(WHEEL_COMMAND), str(stripped)], check=True)
    assert (installed.bin / "cdsmvs-run").read_bytes() == stripped.read_bytes()


def test_command_without_models_gives_the_checkout_builds_depth_maps(installed: Installed, cli_run: CliRun):
    out = installed.work / "cli"
    out.mkdir()
    start = time.monotonic()
    done = installed.run(
        ["cdsmvs-run", "scene", *ESTIMATE, "--disp-thresh", str(DISP_THRESH),
         "--depth-dir", str(out / "depth"), "--out", str(out / "fused.ply"), "-q"],
        log="info,cdsmvs::onnx::runtime=debug",
    )  # fmt: skip
    installed.first_cloud_s = time.monotonic() - start
    assert done.returncode == 0, done.stderr
    # Models and ONNX Runtime are the virtualenv's.
    assert f"models={installed_models(installed)}" in done.stderr, done.stderr
    assert f"path={installed.venv}/lib/" in done.stderr and "onnxruntime/capi" in done.stderr, done.stderr
    pfms = sorted(p.name for p in cli_run.depth_dir.glob("*.pfm"))
    assert len(pfms) == 7 * 4 and sorted(p.name for p in (out / "depth").glob("*.pfm")) == pfms
    for name in pfms:
        assert np.array_equal(read_pfm(out / "depth" / name), read_pfm(cli_run.depth_dir / name)), name
    assert (out / "fused.ply").read_bytes() == cli_run.ply.read_bytes()
    print(
        f"\ninstall (fresh venv, wheel + deps + dask): {installed.install_s:.1f} s; first cloud: "
        f"{installed.first_cloud_s:.1f} s"
    )


ENGINE_SCRIPT = """
import sys, numpy as np, cdsmvs_engine as ce
engine = ce.Engine(views={views}, size={size})
print(engine.models)
scene = ce.Scene.open("scene")
for i in range(len(scene)):
    np.save(f"engine_{{scene.views[i].image_path.stem}}.npy", engine.estimate(scene, i).depth)
"""


def test_engine_without_path_gives_the_checkout_builds_depth_maps(installed: Installed, cli_run: CliRun):
    script = ENGINE_SCRIPT.format(views=VIEWS, size=SIZE)
    done = installed.run(["python", "-c", script])
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == str(installed_models(installed))
    for ref in sorted(cli_run.depth_dir.glob("????????.pfm")):
        got = np.load(installed.work / f"engine_{ref.stem}.npy")
        assert np.array_equal(got, read_pfm(ref)), ref.name


def test_dask_local_cluster_runs_the_installed_command(installed: Installed):
    """Two worker processes find `cdsmvs-run` on their own PATH (no --binary, no CDSMVS_RUN); the
    store they build fuses to the cloud of the checkout's build, one process."""
    ref_store, ref_ply = installed.root / "ref-store", installed.root / "ref.ply"
    fuse = ["--disp-thresh", str(DISP_THRESH), "-q"]
    exe = str(cdsmvs_run())
    models = ["--models", str(REPO / "models")]
    store = ["--work", str(ref_store)]
    subprocess.run([exe, "estimate", str(EXAMPLE), *store, *STORE, *models, "-q"], check=True)
    subprocess.run([exe, "fuse", str(EXAMPLE), *store, "--out", str(ref_ply), *fuse], check=True)
    done = installed.run(
        ["python", "-m", "cdsmvs.distributed", "scene", "--work", "store", "--out", "dask.ply",
         "--local", "2", "--shards", "2", "--fuse-options", " ".join(fuse), "--", *STORE],
    )  # fmt: skip
    assert done.returncode == 0, done.stderr
    assert "[2/2] shard" in done.stderr, done.stderr
    for depth in sorted((ref_store / "depth").iterdir()):
        got = installed.work / "store" / "depth" / depth.name
        assert got.read_bytes() == depth.read_bytes(), depth.name
    assert (installed.work / "dask.ply").read_bytes() == ref_ply.read_bytes()


def test_without_installed_models_the_error_lists_where_it_looked(installed: Installed):
    models = installed_models(installed)
    away = models.with_name("models-away")
    models.rename(away)
    try:
        done = installed.run(["cdsmvs-run", "scene", *ESTIMATE, "--out", "none.ply", "-q"])
        assert done.returncode != 0
        assert "no default models found" in done.stderr and str(models) in done.stderr, done.stderr
        assert str(REPO) not in done.stderr, done.stderr
        assert not (installed.work / "none.ply").exists()
        script = "import cdsmvs_engine as ce\ntry:\n    ce.Engine()\nexcept ce.ModelError as e:\n    print(e)"
        done = installed.run(["python", "-c", script])
        assert done.returncode == 0, done.stderr
        assert "no default models found" in done.stdout and str(models) in done.stdout, done.stdout
    finally:
        away.rename(models)


class _Mirror:
    """A loopback HTTP server (a real one, python's http.server in a thread) serving
    ../shared/weights/official in the authors' layout `pretrained/NAME/FILE`."""

    def __init__(self, official: Path, root: Path) -> None:
        import functools
        import http.server
        import threading

        tree = root / "mirror"
        for name in ("both_dtu_blended",):
            (tree / "pretrained" / name).mkdir(parents=True)
            for f in (official / name).iterdir():
                (tree / "pretrained" / name / f.name).symlink_to(f)
        handler = functools.partial(http.server.SimpleHTTPRequestHandler, directory=str(tree))
        handler.log_message = lambda *a, **k: None  # type: ignore[method-assign]
        self.server = http.server.ThreadingHTTPServer(("127.0.0.1", 0), handler)
        self.thread = threading.Thread(target=self.server.serve_forever, daemon=True)
        self.thread.start()
        self.url = f"http://127.0.0.1:{self.server.server_address[1]}"

    def close(self) -> None:
        self.server.shutdown()
        self.server.server_close()


def test_the_papers_weights_without_torch(installed: Installed):
    """`cdsmvs-run models get` in the fresh virtualenv (no torch), then a reconstruction with
    `--models both_dtu_blended`; `get_models` and `Engine("both_dtu_blended")` from Python."""
    official = REPO.parent / "shared" / "weights" / "official"
    if not official.is_dir():
        if os.environ.get("CI") == "true":
            pytest.fail(f"{official} is missing under CI=true")
        pytest.skip(f"{official} is absent")
    data = installed.root / "xdg-data"
    env = ["env", f"XDG_DATA_HOME={data}"]
    mirror = _Mirror(official.resolve(), installed.root)
    try:
        no_torch = installed.run(["python", "-c", "import torch"])
        assert no_torch.returncode != 0, "torch is importable in the fresh virtualenv"
        start = time.monotonic()
        got = installed.run(
            [*env, "cdsmvs-run", "models", "get", "both_dtu_blended", "--base-url", mirror.url]
        )
        fetch_s = time.monotonic() - start
        assert got.returncode == 0, got.stderr
        folder = data / "cdsmvs" / "models" / "both_dtu_blended"
        assert got.stdout.strip() == str(folder)
        done = installed.run(
            [
                *env,
                "cdsmvs-run",
                "scene",
                *ESTIMATE,
                "--models",
                "both_dtu_blended",
                "--out",
                "paper.ply",
                "-v",
            ],
        )
        assert done.returncode == 0, done.stderr
        assert f"models={folder}" in done.stderr, done.stderr
        assert (installed.work / "paper.ply").stat().st_size > 1000
        listed = installed.run([*env, "cdsmvs-run", "models", "list"])
        assert "both_dtu_blended" in listed.stdout and "never redistributed" in listed.stdout, listed.stdout
        script = (
            "import cdsmvs_engine as ce\n"
            f"p = ce.get_models('both_dtu_blended', base_url={mirror.url!r})\n"
            f"e = ce.Engine('both_dtu_blended', views={VIEWS}, size={SIZE})\n"
            "s = ce.Scene.open('scene')\n"
            "print(p, e.models, e.estimate(s, 0).depth.shape)\n"
            "try:\n    ce.get_models('nope')\n"
            "except ce.InvalidOptionError as err:\n    print('refused:', err)\n"
        )
        py = installed.run([*env, "python", "-c", script])
        assert py.returncode == 0, py.stderr
        assert py.stdout.startswith(f"{folder} {folder} ({SIZE[1]}, {SIZE[0]})"), py.stdout
        assert "refused: unknown published model" in py.stdout, py.stdout
        print(f"\nmodels get both_dtu_blended from the loopback server, installed: {fetch_s:.2f} s")
    finally:
        mirror.close()


def _glibc_versions(elf: Path) -> set[tuple[int, ...]]:
    """The GLIBC_x.y symbol versions `elf` needs (its dynamic symbol table, `objdump -T`)."""
    dump = subprocess.run(["objdump", "-T", str(elf)], capture_output=True, text=True, check=True).stdout
    found = set()
    for word in dump.split():
        ver = word.strip("()")
        if ver.startswith("GLIBC_") and ver[6:].replace(".", "").isdigit():
            found.add(tuple(int(x) for x in ver[6:].split(".")))
    return found


def test_the_wheels_binaries_need_glibc_2_28_at_most(tmp_path: Path):
    """The command and the module, as the wheel holds them, need no symbol newer than glibc 2.28."""
    with zipfile.ZipFile(the_wheel()) as z:
        names = [n for n in z.namelist() if n.endswith("/scripts/cdsmvs-run") or n.endswith(".abi3.so")]
        assert len(names) == 2, names
        for n in names:
            path = Path(z.extract(n, tmp_path))
            versions = _glibc_versions(path)
            assert versions, f"{n}: no GLIBC symbol versions (not dynamically linked against glibc?)"
            assert max(versions) <= GLIBC_FLOOR, f"{n} needs GLIBC_{'.'.join(map(str, max(versions)))}"


def test_auditwheel_names_the_wheels_platform():
    wheel = the_wheel()
    try:
        import auditwheel  # noqa: F401
    except ImportError:
        subprocess.run([sys.executable, "-m", "pip", "install", "-q", "auditwheel"], check=True, timeout=600)
    shown = subprocess.run(
        [sys.executable, "-m", "auditwheel", "show", str(wheel)], capture_output=True, text=True
    )
    assert shown.returncode == 0, shown.stderr
    print("\n" + shown.stdout)
    assert "manylinux_2_28_x86_64" in shown.stdout, shown.stdout
