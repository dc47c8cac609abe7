"""`cdsmvs.distributed` checks before it submits and after: worker counts that cannot start, a
binary that does nothing, options that do not parse, a scheduler that does not answer, a cloud
without points. Each ends in one `error:` line and exit status 1, within seconds, on a real
LocalCluster where one is needed."""

from __future__ import annotations

import os
import socket
import stat
import time
from pathlib import Path

import pytest
from conftest import REPO, require_path

try:
    import distributed  # noqa: F401
except ImportError:  # the optional extra; `make test` installs it
    if os.environ.get("CI") == "true":
        raise
    pytest.skip(
        "dask.distributed is not installed (pip install 'cdsmvs[distributed]')", allow_module_level=True
    )

from cdsmvs.distributed import (
    RunError,
    check_binary,
    check_estimate_options,
    error_line,
    fuse_store,
    main,
    run_shard,
)

EXE = REPO / "target" / "release" / "cdsmvs-run"
SCENE = REPO / "examples" / "synthetic"
ESTIMATE = ["--size", "128x128", "--views", "3", "--threads", "1"]
FUSE = ["--disp-thresh", "0.5", "--threads", "1", "-q"]


def fake_binary(tmp_path: Path, body: str) -> Path:
    """A shell script standing in for cdsmvs-run."""
    p = tmp_path / "fake-cdsmvs-run"
    p.write_text("#!/bin/sh\n" + body + "\n")
    p.chmod(p.stat().st_mode | stat.S_IXUSR)
    return p


def args(tmp_path: Path, *extra: str, binary: Path = EXE) -> list[str]:
    return [str(SCENE), "--work", str(tmp_path / "w"), "--out", str(tmp_path / "f.ply"), "--binary",
            str(binary), "--fuse-options", " ".join(FUSE), *extra]  # fmt: skip


def one_error(capsys: pytest.CaptureFixture[str]) -> str:
    err = capsys.readouterr().err
    lines = [ln for ln in err.splitlines() if ln.startswith("error:")]
    assert len(lines) == 1, err
    assert "Traceback" not in err, err
    return lines[0]


def test_worker_counts_that_cannot_start_are_errors_not_waits(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    require_path(EXE, "cargo build --release")
    for n in ("0", "-1", "100000"):
        t = time.monotonic()
        assert main([*args(tmp_path, "--local", n)]) == 1
        assert time.monotonic() - t < 30
        assert f"--local {n}" in one_error(capsys)
    # Workers that do not come up in time (a real LocalCluster, given no time): named, not a hang.
    t = time.monotonic()
    assert main([*args(tmp_path, "--local", "2", "--worker-timeout", "0.001"), "--", *ESTIMATE]) == 1
    assert time.monotonic() - t < 60
    line = one_error(capsys)
    assert "--worker-timeout" in line and "of 2 worker" in line, line
    assert not (tmp_path / "f.ply").exists()


def test_a_binary_that_does_nothing_is_refused_before_and_after(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    for body in ("exit 0", "echo hello", "exit 3"):
        fake = fake_binary(tmp_path, body)
        with pytest.raises(RunError, match="is not cdsmvs-run"):
            check_binary(str(fake))
        assert main([*args(tmp_path, "--local", "1", binary=fake)]) == 1
        assert "is not cdsmvs-run" in one_error(capsys)
    # One that answers --version but does nothing else: its options "check" exits 0, its shards
    # print no summary, its fuse writes no cloud.
    fake = fake_binary(tmp_path, 'if [ "$1" = --version ]; then echo "cdsmvs-run 0.1.0"; fi; exit 0')
    assert check_binary(str(fake)) == "cdsmvs-run 0.1.0"
    with pytest.raises(RunError, match="estimate options"):
        check_estimate_options(str(fake), ESTIMATE)
    with pytest.raises(RunError, match="without its summary line"):
        run_shard(str(fake), str(SCENE), str(tmp_path / "w"), 0, 1, ESTIMATE)
    with pytest.raises(RunError, match="no point cloud"):
        fuse_store(str(fake), SCENE, tmp_path / "w", tmp_path / "f.ply", FUSE)
    with pytest.raises(RunError, match="not found"):
        check_binary(str(tmp_path / "nothing-here"))


def test_options_that_do_not_parse_fail_before_submitting_with_their_own_error_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    require_path(EXE, "cargo build --release")
    assert main([*args(tmp_path, "--local", "1"), "--", *ESTIMATE, "--bogus-option"]) == 1
    line = one_error(capsys)
    assert "--bogus-option" in line and "For more information" not in line, line
    assert main([*args(tmp_path, "--local", "1"), "--", *ESTIMATE, "--views", "0"]) == 1
    assert "--views" in one_error(capsys)
    assert main([*args(tmp_path, "--local", "1"), "--", *ESTIMATE, "-q"]) == 1
    assert "-q" in one_error(capsys)
    assert not (tmp_path / "w").exists(), "nothing submitted, no store made"
    # A shard's own error (clap's usage lines after it) is the line reported.
    clap = "error: unexpected argument '--x' found\n\nUsage: cdsmvs-run estimate\n\n"
    clap += "For more information, try '--help'.\n"
    assert error_line(clap, "") == "unexpected argument '--x' found"


def test_an_unreachable_scheduler_is_named_within_its_timeout(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    require_path(EXE, "cargo build --release")
    # A port nothing listens on (bound, then closed).
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    t = time.monotonic()
    assert main([*args(tmp_path, "--scheduler", f"tcp://127.0.0.1:{port}", "--connect-timeout", "2")]) == 1
    assert time.monotonic() - t < 20
    line = one_error(capsys)
    assert f"127.0.0.1:{port}" in line and "--connect-timeout" in line, line


def test_a_cloud_without_points_is_an_error(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    require_path(EXE, "cargo build --release")
    fuse = "--disp-thresh 0.00001 --num-consistent 6 --all-views --threads 1 -q"
    a = args(tmp_path, "--local", "1", "--shards", "1")
    a[a.index("--fuse-options") + 1] = fuse
    assert main([*a, "--", *ESTIMATE]) == 1
    line = one_error(capsys)
    assert "no point" in line, line
