"""`cdsmvs.distributed` on a LocalCluster of 2 worker processes, one of them SIGKILLed while it runs
a task: the store and the cloud must equal those of a single `cdsmvs-run estimate` process."""

from __future__ import annotations

import os
import signal
import subprocess
import threading
import time
from pathlib import Path

import pytest
from conftest import REPO, require_path

try:
    import distributed
except ImportError:  # the optional extra; `make test` installs it
    if os.environ.get("CI") == "true":
        raise
    pytest.skip(
        "dask.distributed is not installed (pip install 'cdsmvs[distributed]')", allow_module_level=True
    )

from cdsmvs.distributed import build_store, fuse_store, main

EXE = REPO / "target" / "release" / "cdsmvs-run"
SCENE = REPO / "examples" / "synthetic"
ESTIMATE = ["--size", "320x256", "--views", "3", "--threads", "1"]
FUSE = ["--disp-thresh", "0.5", "--threads", "1", "-q"]


def store_files(root: Path) -> dict[str, bytes]:
    """Every file of a store but the lock files."""
    out = {}
    for sub in ("", "depth", "records"):
        for p in sorted((root / sub).iterdir()):
            if p.is_file():
                out[str(p.relative_to(root))] = p.read_bytes()
    return out


def test_dask_run_with_a_killed_worker_equals_one_process(tmp_path: Path) -> None:
    require_path(EXE, "cargo build --release")
    ref, ref_ply = tmp_path / "ref", tmp_path / "ref.ply"
    subprocess.run([str(EXE), "estimate", str(SCENE), "--work", str(ref), *ESTIMATE, "-q"], check=True)
    assert fuse_store(str(EXE), SCENE, ref, ref_ply, FUSE) is not None

    work, out = tmp_path / "work", tmp_path / "dask.ply"
    killed: list[int] = []
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster,
        distributed.Client(cluster) as client,
    ):

        def kill_a_busy_worker() -> None:
            deadline = time.time() + 120
            while time.time() < deadline:
                records = list((work / "records").glob("*.json")) if (work / "records").is_dir() else []
                busy = [w for w, keys in client.processing().items() if keys]
                if records and busy:
                    pid = client.run(os.getpid, workers=[busy[0]])[busy[0]]
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                    return
                time.sleep(0.02)

        killer = threading.Thread(target=kill_a_busy_worker)
        killer.start()
        results = build_store(client, SCENE, work, 4, ESTIMATE, str(EXE))
        killer.join()
    assert killed, "no worker was killed while busy"
    assert sorted(r.shard for r in results) == ["0/4", "1/4", "2/4", "3/4"]
    assert sum(r.views for r in results) == 7
    # The killed worker's child process may still finish its view: wait for stray writers.
    time.sleep(1.0)
    got, want = store_files(work), store_files(ref)
    assert sorted(got) == sorted(want)
    for name in want:
        assert got[name] == want[name], f"{name} differs"
    fuse_store(str(EXE), SCENE, work, out, FUSE)
    assert out.read_bytes() == ref_ply.read_bytes()


def test_command_line_runs_a_local_cluster_and_names_bad_input(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    require_path(EXE, "cargo build --release")
    work, out = tmp_path / "w", tmp_path / "f.ply"
    args = [str(SCENE), "--work", str(work), "--out", str(out), "--local", "2", "--shards", "3",
            "--binary", str(EXE), "--fuse-options", " ".join(FUSE), "--", *ESTIMATE]  # fmt: skip
    assert main(args) == 0
    assert out.stat().st_size > 1000
    err = capsys.readouterr().err
    assert "[3/3] shard" in err
    # Other options on the same store: the task's error line comes back, naming the field.
    assert main([*args[: -len(ESTIMATE)], *ESTIMATE, "--numdepth", "96"]) == 1
    err = capsys.readouterr().err
    assert "numdepth" in err and "--restart" in err, err
