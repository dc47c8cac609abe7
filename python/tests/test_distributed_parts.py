"""`cdsmvs.distributed` fusing in parts (`--fuse-parts`) on a LocalCluster of 2 worker processes,
one SIGKILLed while it fuses a part: the merged cloud must equal one `cdsmvs-run fuse`, byte for
byte; a missing or stale part is a named error of the merge."""

from __future__ import annotations

import json
import os
import shutil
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

from cdsmvs.distributed import RunError, fuse_parts, fuse_store, main, part_file

EXE = REPO / "target" / "release" / "cdsmvs-run"
SCENE = REPO / "examples" / "synthetic"
ESTIMATE = ["--size", "320x256", "--views", "3", "--threads", "1"]
FUSE = ["--disp-thresh", "0.5", "--neighbours", "4", "--threads", "1"]


@pytest.fixture(scope="module")
def store(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, bytes]:
    require_path(EXE, "cargo build --release")
    root = tmp_path_factory.mktemp("parts")
    work, ply = root / "store", root / "one.ply"
    subprocess.run([str(EXE), "estimate", str(SCENE), "--work", str(work), *ESTIMATE, "-q"], check=True)
    fuse_store(str(EXE), SCENE, work, ply, [*FUSE, "-q"])
    return work, ply.read_bytes()


def test_parts_on_dask_with_a_killed_worker_equal_one_fuse(store: tuple[Path, bytes], tmp_path: Path) -> None:
    work, want = store
    out = tmp_path / "merged.ply"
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
                busy = [w for w, keys in client.processing().items() if any("fuse-part" in k for k in keys)]
                if busy:
                    pid = client.run(os.getpid, workers=[busy[0]])[busy[0]]
                    os.kill(pid, signal.SIGKILL)
                    killed.append(pid)
                    return
                time.sleep(0.005)

        killer = threading.Thread(target=kill_a_busy_worker)
        killer.start()
        results = fuse_parts(client, str(EXE), SCENE, work, out, 6, FUSE)
        killer.join()
    assert killed, "no worker was killed while it fused a part"
    assert [r.part for r in results] == [f"{k}/6" for k in range(6)]
    assert out.read_bytes() == want, "the merged parts differ from one fuse"
    assert sum(r.points for r in results) > 1000


def test_merge_names_a_missing_or_stale_part(store: tuple[Path, bytes], tmp_path: Path) -> None:
    work, want = store
    base = [str(EXE), "fuse", str(SCENE), "--work", str(work), *FUSE]
    for k in range(3):
        subprocess.run([*base, "--part", f"{k}/3", "--out", str(part_file(work, k, 3))], check=True)
    # Done already: skipped, the record says so.
    again = subprocess.run(
        [*base, "--part", "1/3", "--out", str(part_file(work, 1, 3))], capture_output=True, text=True
    )
    assert again.returncode == 0 and "skipped" in again.stderr, again.stderr
    out = tmp_path / "m.ply"
    subprocess.run([*base, "--merge", "3", "--out", str(out), "-q"], check=True)
    assert out.read_bytes() == want
    # Other fusion options than the parts': every part is stale, the first is named.
    stale = subprocess.run(
        [*base, "--num-consistent", "3", "--merge", "3", "--out", str(out)], capture_output=True, text=True
    )
    assert stale.returncode == 1 and "part 0/3 is stale" in stale.stderr, stale.stderr
    # A part file changed after it was fused.
    rec = json.loads((work / "parts" / "part-2-of-3.json").read_text())
    part = work / rec["file"]  # relative to the store
    part.write_bytes(part.read_bytes()[:-39])
    bad = subprocess.run([*base, "--merge", "3", "--out", str(out)], capture_output=True, text=True)
    assert bad.returncode == 1 and "part 2/3" in bad.stderr and "differs from its record" in bad.stderr, (
        bad.stderr
    )
    # A part never fused.
    (work / "parts" / "part-1-of-3.json").unlink()
    gone = subprocess.run([*base, "--merge", "3", "--out", str(out)], capture_output=True, text=True)
    assert gone.returncode == 1 and "part 1/3 has not been fused" in gone.stderr, gone.stderr
    assert out.read_bytes() == want, "a failed merge must leave the earlier output as it was"
    with pytest.raises(RunError, match="--out"):
        fuse_parts(None, str(EXE), SCENE, work, out, 2, ["--out", "x.ply"])


def test_command_line_fuses_in_parts(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    require_path(EXE, "cargo build --release")
    work, out = tmp_path / "w", tmp_path / "f.ply"
    args = [str(SCENE), "--work", str(work), "--out", str(out), "--local", "2", "--shards", "3",
            "--fuse-parts", "3", "--binary", str(EXE), "--fuse-options", " ".join(FUSE),
            "--", *ESTIMATE]  # fmt: skip
    assert main(args) == 0
    err = capsys.readouterr().err
    assert "[3/3] part" in err and "3 parts merged" in err, err
    one = tmp_path / "one.ply"
    fuse_store(str(EXE), SCENE, work, one, [*FUSE, "-q"])
    assert out.read_bytes() == one.read_bytes()


def tree_bytes(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_merge_writes_the_sparse_model_and_workspace_of_one_fuse(
    store: tuple[Path, bytes], tmp_path: Path
) -> None:
    """The merge's --sparse-out and --colmap-workspace (fused.ply.vis included) are one fuse's,
    file for file; the parts run on Dask without those options. A moved store still merges; a part
    of an older format is refused by name."""
    work, want = store
    extra = ["--sparse-out", str(tmp_path / "sp-one"), "--sparse-max-points", "2000",
             "--colmap-workspace", str(tmp_path / "ws-one")]  # fmt: skip
    fuse_store(str(EXE), SCENE, work, tmp_path / "one.ply", [*FUSE, *extra, "-q"])
    merged = ["--sparse-out", str(tmp_path / "sp"), "--sparse-max-points=2000",
              "--colmap-workspace", str(tmp_path / "ws")]  # fmt: skip
    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None
        ) as cluster,
        distributed.Client(cluster) as client,
    ):
        fuse_parts(client, str(EXE), SCENE, work, tmp_path / "m.ply", 3, [*FUSE, *merged])
    assert (tmp_path / "m.ply").read_bytes() == want
    for one, got in [("sp-one", "sp"), ("ws-one", "ws")]:
        a, b = tree_bytes(tmp_path / one), tree_bytes(tmp_path / got)
        assert sorted(a) == sorted(b), (sorted(a), sorted(b))
        assert len(a) >= 4 and "fused.ply.vis" in tree_bytes(tmp_path / "ws")
        for name in a:
            assert a[name] == b[name], f"{got}/{name} differs from one fuse's"
    # The store moved (records name part files relative to it): the merge still finds the parts.
    moved = tmp_path / "moved"
    shutil.copytree(work, moved)
    base = [str(EXE), "fuse", str(SCENE), "--work", str(moved), *FUSE, "-q"]
    subprocess.run([*base, "--merge", "3", "--out", str(tmp_path / "mv.ply")], check=True)
    assert (tmp_path / "mv.ply").read_bytes() == want
    # A part file or record of the first part format (no tracks) is named, with what to do.
    rec_path = moved / "parts" / "part-1-of-3.json"
    rec = json.loads(rec_path.read_text())
    rec_path.write_text(json.dumps({**rec, "format": 1}))
    old = subprocess.run(
        [*base, "--merge", "3", "--out", str(tmp_path / "x.ply")], capture_output=True, text=True
    )
    named = "part 1/3 was fused by another cdsmvs (part format 1"
    assert old.returncode == 1 and named in old.stderr, old.stderr
    # --part refuses what only the merge writes.
    refused = subprocess.run(
        [*base, "--part", "0/3", "--out", str(tmp_path / "p.ply"), "--sparse-out", str(tmp_path / "s")],
        capture_output=True, text=True,
    )  # fmt: skip
    assert refused.returncode == 1 and "give it to `fuse --merge N`" in refused.stderr, refused.stderr
