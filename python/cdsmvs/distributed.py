"""A depth store built on a Dask cluster, then one fusion.

    python -m cdsmvs.distributed SCENE --work DIR --out fused.ply [--scheduler ADDRESS | --local N]
        [--shards N] [--fuse-options "..."] [-- ESTIMATE OPTIONS]

Each task runs ``cdsmvs-run estimate SCENE --work DIR --shard K/N OPTIONS`` on a worker; DIR and
SCENE must be the same paths on every worker (a shared file system). The store makes this safe
and exact: each view is written under a per-view lock and its record last, so a task whose
worker dies is simply run again by the scheduler (``distributed.scheduler.allowed-failures``),
finds the views already finished and redoes only the one that was cut off. When every shard is
done, ``cdsmvs-run fuse`` runs once, here, and writes the cloud.

Options after ``--`` go to every estimate task (``--models``, ``--max-size``, ``--views``, ..);
``--fuse-options`` to the fusion (``--disp-thresh 0.5 --neighbours 10``). ``dask[distributed]``
is the optional extra ``distributed`` of this package (``pip install 'cdsmvs[distributed]'``).
"""

from __future__ import annotations

import argparse
import os
import re
import shlex
import shutil
import subprocess
import sys
import sysconfig
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

REPO_BINARY = Path(__file__).resolve().parents[2] / "target" / "release" / "cdsmvs-run"
SUMMARY = re.compile(
    r"(\d+) views: (\d+) skipped \(record matches\), (\d+) estimated, (\d+) recomputed \(stale\), "
    r"(\d+) done by another process, (\d+) without source views"
)


COMMAND = "cdsmvs-run"


def find_binary(explicit: str | None = None) -> str:
    """``explicit``, else ``$CDSMVS_RUN`` (a path used as given on every worker), else the bare name
    ``cdsmvs-run`` when it is installed here (each worker then finds its own, see
    :func:`resolve_binary`), else this checkout's build."""
    for cand in (explicit, os.environ.get("CDSMVS_RUN")):
        if cand:
            return cand
    if resolve_binary(COMMAND):
        return COMMAND
    if REPO_BINARY.is_file():
        return str(REPO_BINARY)
    raise SystemExit(
        f"error: {COMMAND} not found: pip install the cdsmvs_engine wheel, pass --binary or set CDSMVS_RUN"
    )


def resolve_binary(binary: str) -> str | None:
    """A path as given; a bare name from this process's PATH, else from this interpreter's scripts
    folder (where pip installed the wheel's command, also when the environment is not activated)."""
    if os.sep in binary:
        return binary
    found = shutil.which(binary)
    if found:
        return found
    scripts = Path(sysconfig.get_path("scripts")) / binary
    return str(scripts) if scripts.is_file() and os.access(scripts, os.X_OK) else None


@dataclass
class ShardResult:
    """What one ``estimate --shard`` task did (counts from its summary line)."""

    shard: str
    host: str
    views: int = 0
    skipped: int = 0
    estimated: int = 0
    recomputed: int = 0
    done_elsewhere: int = 0


def run_shard(binary: str, scene: str, work: str, k: int, n: int, options: Sequence[str]) -> ShardResult:
    """One task: ``cdsmvs-run estimate --shard k/n`` on this worker; raises with its error line."""
    exe = resolve_binary(binary)
    if exe is None:
        raise RuntimeError(
            f"shard {k}/{n}: {binary} not found on {os.uname().nodename} (PATH, "
            f"{sysconfig.get_path('scripts')}): pip install the cdsmvs_engine wheel on every worker"
        )
    cmd = [exe, "estimate", scene, "--work", work, "--shard", f"{k}/{n}", *options]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
        raise RuntimeError(f"shard {k}/{n}: {lines[-1] if lines else f'exit status {proc.returncode}'}")
    res = ShardResult(shard=f"{k}/{n}", host=os.uname().nodename)
    m = SUMMARY.search(proc.stderr)
    if m:
        res.views, res.skipped, res.estimated, res.recomputed, res.done_elsewhere = (
            int(g) for g in m.groups()[:5]
        )
    return res


@dataclass
class RunReport:
    shards: list[ShardResult] = field(default_factory=list)
    fuse_stderr: str = ""


def build_store(
    client: object,
    scene: Path,
    work: Path,
    shards: int,
    estimate_options: Sequence[str],
    binary: str,
    on_done: Callable[[ShardResult, int, int], None] | None = None,
) -> list[ShardResult]:
    """Submit the ``shards`` estimate tasks to ``client`` (a ``distributed.Client``) and wait."""
    from distributed import as_completed

    work.mkdir(parents=True, exist_ok=True)
    futures = [
        client.submit(  # type: ignore[attr-defined]
            run_shard, binary, str(scene), str(work), k, shards, list(estimate_options),
            key=f"cdsmvs-estimate-{k}-of-{shards}-{work.name}", pure=False,
        )
        for k in range(shards)
    ]  # fmt: skip
    done: list[ShardResult] = []
    for fut in as_completed(futures):
        res = fut.result()
        done.append(res)
        if on_done:
            on_done(res, len(done), shards)
    return sorted(done, key=lambda r: int(r.shard.split("/")[0]))


def fuse_store(binary: str, scene: Path, work: Path, out: Path, fuse_options: Sequence[str]) -> str:
    """``cdsmvs-run fuse`` here; returns its stderr (raises with it on failure)."""
    exe = resolve_binary(binary) or binary
    cmd = [exe, "fuse", str(scene), "--work", str(work), "--out", str(out), *fuse_options]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"fuse failed:\n{proc.stderr}")
    return proc.stderr


def default_shards(client: object) -> int:
    """Four tasks per worker thread: small tasks balance the load and lose little to a dead worker."""
    info = client.scheduler_info()  # type: ignore[attr-defined]
    threads = sum(w.get("nthreads", 1) for w in info.get("workers", {}).values())
    return max(1, 4 * threads)


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    estimate_options: list[str] = []
    if "--" in argv:
        i = argv.index("--")
        argv, estimate_options = argv[:i], argv[i + 1 :]
    ap = argparse.ArgumentParser(
        prog="python -m cdsmvs.distributed",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("scene", type=Path)
    ap.add_argument("--work", type=Path, required=True, help="the depth store, on a folder every worker sees")
    ap.add_argument("--out", type=Path, default=Path("fused.ply"))
    where = ap.add_mutually_exclusive_group()
    where.add_argument("--scheduler", help="address of a running Dask scheduler (tcp://host:8786)")
    where.add_argument("--local", type=int, metavar="N", help="start a local cluster of N worker processes")
    ap.add_argument("--shards", type=int, help="estimate tasks [default: 4 per worker thread]")
    ap.add_argument("--fuse-options", default="", help="options for `cdsmvs-run fuse`, one string")
    ap.add_argument("--binary", help="cdsmvs-run, the same path on every worker [default: each worker's own]")
    a = ap.parse_args(argv)
    try:
        from distributed import Client, LocalCluster
    except ImportError:
        print("error: dask.distributed is not installed: pip install 'cdsmvs[distributed]'", file=sys.stderr)
        return 1
    if a.shards is not None and a.shards < 1:
        print(f"error: --shards {a.shards}: need at least 1", file=sys.stderr)
        return 1
    binary = find_binary(a.binary)
    scene, work, out = a.scene.resolve(), a.work.resolve(), a.out.resolve()
    if a.scheduler:
        client = Client(a.scheduler)
        cluster = None
    else:
        cluster = LocalCluster(n_workers=a.local or 2, threads_per_worker=1, processes=True)
        client = Client(cluster)
    try:
        shards = a.shards or default_shards(client)
        print(f"{shards} estimate tasks on {client.dashboard_link}", file=sys.stderr)

        def progress(res: ShardResult, i: int, n: int) -> None:
            print(
                f"[{i}/{n}] shard {res.shard} on {res.host}: {res.estimated} estimated, "
                f"{res.skipped} skipped, {res.recomputed} recomputed, {res.done_elsewhere} done elsewhere",
                file=sys.stderr,
                flush=True,
            )

        try:
            build_store(client, scene, work, shards, estimate_options, binary, progress)
            log = fuse_store(binary, scene, work, out, shlex.split(a.fuse_options))
        except RuntimeError as e:
            print(f"error: {e}", file=sys.stderr)
            return 1
        print(log, end="", file=sys.stderr)
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
