"""A depth store built on a Dask cluster, then one fusion (or a fusion in parts on the cluster).

    python -m cdsmvs.distributed SCENE --work DIR --out fused.ply [--scheduler ADDRESS | --local N]
        [--shards N] [--fuse-parts N] [--fuse-options "..."] [-- ESTIMATE OPTIONS]

Each task runs ``cdsmvs-run estimate SCENE --work DIR --shard K/N OPTIONS`` on a worker; DIR and
SCENE must be the same paths on every worker (a shared file system). The store makes this safe
and exact: each view is written under a per-view lock and its record last, so a task whose
worker dies is simply run again by the scheduler (``distributed.scheduler.allowed-failures``),
finds the views already finished and redoes only the one that was cut off. When every shard is
done, ``cdsmvs-run fuse`` runs once, here, and writes the cloud; with ``--fuse-parts N`` the fusion
runs as N tasks ``cdsmvs-run fuse --part K/N`` on the workers (exact parts of one cloud, written to
``DIR/parts/``) and only their streaming merge (``fuse --merge N``) runs here.

Before any task is submitted the runner checks that the binary runs (``--version``), that the
estimate options parse, that the scheduler answers within ``--connect-timeout`` seconds and that the
workers start (``--local N``) or exist (``--scheduler``) within ``--worker-timeout``; after, that every
shard printed its summary and that the cloud exists and has points. A failure ends in one
``error:`` line (a shard's own error line, not clap's ``For more information``) and exit status 1.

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


class RunError(RuntimeError):
    """A check or a task of the distributed run failed; ``str(e)`` says which and what to do."""


def error_line(stderr: str, fallback: str) -> str:
    """The first ``error:`` line of a cdsmvs-run's stderr (clap puts usage and ``For more
    information, try '--help'`` after it), without the prefix; else its last line; else
    ``fallback``."""
    lines = [ln.strip() for ln in stderr.splitlines() if ln.strip()]
    for ln in lines:
        if ln.startswith("error:"):
            return ln[len("error:") :].strip()
    return lines[-1] if lines else fallback


def check_binary(binary: str, timeout: float = 30.0) -> str:
    """Runs ``binary --version``: it must exit 0 within ``timeout`` and name itself cdsmvs-run.
    Returns the version line."""
    try:
        proc = subprocess.run([binary, "--version"], capture_output=True, text=True, timeout=timeout)
    except FileNotFoundError:
        raise RunError(f"{binary}: not found; pass --binary PATH to cdsmvs-run") from None
    except PermissionError:
        raise RunError(f"{binary}: not executable (chmod +x it, or pass another --binary)") from None
    except OSError as e:
        raise RunError(f"{binary}: cannot be run ({e}); pass cdsmvs-run with --binary") from None
    except subprocess.TimeoutExpired:
        raise RunError(f"{binary} --version did not finish within {timeout:g} s; is it cdsmvs-run?") from None
    line = proc.stdout.strip().splitlines()[0] if proc.stdout.strip() else ""
    if proc.returncode != 0 or not line.startswith("cdsmvs-run"):
        got = line or error_line(proc.stderr, f"exit status {proc.returncode}, no output")
        raise RunError(f"{binary} is not cdsmvs-run (`--version` gave: {got}); pass cdsmvs-run with --binary")
    return line


#: A scene path that cannot exist: the options check runs `estimate` on it, so it stops right after
#: the options were parsed and validated, at the scene.
PROBE_SCENE = "/nonexistent/cdsmvs-distributed-options-check"


def check_estimate_options(binary: str, options: Sequence[str], timeout: float = 60.0) -> None:
    """Runs ``binary estimate`` with ``options`` on a scene that does not exist: options that do not
    parse (clap's exit status 2) or that the engine refuses fail here, before any task is submitted,
    with the binary's own error line."""
    for own in ("-q", "--quiet", "--shard", "--work"):
        if any(o == own or o.startswith(own + "=") for o in options):
            raise RunError(
                f"estimate options: {own} is the runner's own (it reads each shard's summary); drop it"
            )
    cmd = [binary, "estimate", PROBE_SCENE, "--work", PROBE_SCENE + "-work", "--shard", "0/1", *options, "-q"]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout)
    except subprocess.TimeoutExpired:
        raise RunError(f"the options check took over {timeout:g} s: {shlex.join(options)}") from None
    if proc.returncode == 0 or PROBE_SCENE not in proc.stderr:
        line = error_line(proc.stderr, f"exit status {proc.returncode}")
        raise RunError(f"estimate options {shlex.join(options) or '(none)'}: {line}")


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
    """One task: ``cdsmvs-run estimate --shard k/n`` on this worker; raises with its error line,
    and when it printed no summary (a binary that did nothing)."""
    exe = resolve_binary(binary)
    if exe is None:
        raise RunError(
            f"shard {k}/{n}: {binary} not found on {os.uname().nodename} (PATH, "
            f"{sysconfig.get_path('scripts')}): pip install the cdsmvs_engine wheel on every worker"
        )
    cmd = [exe, "estimate", scene, "--work", work, "--shard", f"{k}/{n}", *options]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    host = os.uname().nodename
    if proc.returncode != 0:
        line = error_line(proc.stderr, f"exit status {proc.returncode}")
        raise RunError(f"shard {k}/{n} on {host}: {line}")
    m = SUMMARY.search(proc.stderr)
    if m is None:
        raise RunError(
            f"shard {k}/{n} on {host}: {binary} exited 0 without its summary line (options with -q, or not "
            f"cdsmvs-run?); stderr: {error_line(proc.stderr, '(empty)')}"
        )
    res = ShardResult(shard=f"{k}/{n}", host=host)
    counts = (int(g) for g in m.groups()[:5])
    res.views, res.skipped, res.estimated, res.recomputed, res.done_elsewhere = counts
    return res


@dataclass
class RunReport:
    shards: list[ShardResult] = field(default_factory=list)
    fuse_stderr: str = ""


def start_cluster(n_workers: int, timeout: float) -> tuple[object, object]:
    """A LocalCluster of ``n_workers`` single-threaded worker processes and its client; raises when
    they do not all start within ``timeout`` seconds (the cluster is closed then)."""
    from distributed import Client, LocalCluster

    cluster = LocalCluster(n_workers=0, threads_per_worker=1, processes=True, dashboard_address=None)
    client = Client(cluster)
    try:
        cluster.scale(n_workers)
        wait_for_workers(client, n_workers, timeout, "--local")
    except BaseException:
        client.close()
        cluster.close()
        raise
    return cluster, client


def wait_for_workers(client: object, n: int, timeout: float, option: str) -> None:
    """Waits until ``n`` workers are connected; raises naming ``option`` after ``timeout`` s."""
    try:
        client.wait_for_workers(n, timeout=timeout)  # type: ignore[attr-defined]
    except (TimeoutError, OSError):
        have = len(client.scheduler_info().get("workers", {}))  # type: ignore[attr-defined]
        raise RunError(
            f"{option}: {have} of {n} worker(s) running after {timeout:g} s (--worker-timeout); ask for "
            f"fewer workers or start them (dask worker ADDRESS)"
        ) from None


def connect(address: str, timeout: float) -> object:
    """A client of the scheduler at ``address``; raises naming the address and the timeout when it
    does not answer within ``timeout`` seconds."""
    from distributed import Client

    try:
        return Client(address, timeout=timeout)
    except (OSError, TimeoutError, ValueError) as e:
        why = str(e).splitlines()[0] if str(e) else type(e).__name__
        raise RunError(
            f"--scheduler {address}: no answer within {timeout:g} s (--connect-timeout): {why}; check the "
            f"address (tcp://HOST:8786) and that `dask scheduler` runs there"
        ) from None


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
    got = sorted(done, key=lambda r: int(r.shard.split("/")[0]))
    if [r.shard for r in got] != [f"{k}/{shards}" for k in range(shards)]:
        reported = ", ".join(r.shard for r in got)
        raise RunError(f"only shards {reported} of {shards} reported; run again (it resumes)")
    return got


def ply_vertex_count(path: Path) -> int | None:
    """The vertex count in a PLY's header; ``None`` when ``path`` is missing or no PLY."""
    try:
        with open(path, "rb") as f:
            head = f.read(4096)
    except OSError:
        return None
    if not head.startswith(b"ply"):
        return None
    m = re.search(rb"element vertex (\d+)", head)
    return int(m.group(1)) if m else None


def fuse_store(binary: str, scene: Path, work: Path, out: Path, fuse_options: Sequence[str]) -> str:
    """``cdsmvs-run fuse`` here; returns its stderr. Raises with its error line when it fails, and
    when the cloud is missing or has no points."""
    exe = resolve_binary(binary) or binary
    cmd = [exe, "fuse", str(scene), "--work", str(work), "--out", str(out), *fuse_options]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RunError(f"fuse: {error_line(proc.stderr, f'exit status {proc.returncode}')}")
    n = ply_vertex_count(out)
    if n is None:
        raise RunError(f"fuse exited 0 but wrote no point cloud at {out}; is {binary} cdsmvs-run?")
    if n == 0:
        raise RunError(
            f"fuse wrote {out} with no point: no depth agreed across views (loosen --fuse-options, e.g. "
            f"--disp-thresh 0.5 or a lower --num-consistent)"
        )
    return proc.stderr


#: Options of ``fuse`` the part runner sets itself.
PART_OWN = ("--out", "--part", "--merge", "--all-views")

#: Options of ``fuse`` (each with a value) that only the merge takes: it writes them from the
#: parts' tracks.
MERGE_ONLY = ("--sparse-out", "--sparse-max-points", "--colmap-workspace")


def split_merge_options(options: Sequence[str]) -> tuple[list[str], list[str]]:
    """``options`` as (those of every part, those of the merge alone: ``MERGE_ONLY``)."""
    parts: list[str] = []
    merge: list[str] = []
    it = iter(options)
    for o in it:
        name = o.split("=", 1)[0]
        if name in MERGE_ONLY:
            merge.append(o)
            if "=" not in o:
                value = next(it, None)
                if value is None:
                    raise RunError(f"fuse options: {o} needs a value")
                merge.append(value)
        else:
            parts.append(o)
    return parts, merge


@dataclass
class PartResult:
    """What one ``fuse --part`` task did (from the part's record in the store)."""

    part: str
    host: str
    points: int
    reference_views: int
    margin: float
    attempts: int


def part_file(work: Path, k: int, n: int) -> Path:
    """Where part ``k`` of ``n`` is written: beside its record in the store's ``parts/`` folder."""
    return work / "parts" / f"part-{k}-of-{n}.ply"


def run_part(binary: str, scene: str, work: str, k: int, n: int, options: Sequence[str]) -> PartResult:
    """One task: ``cdsmvs-run fuse --part k/n`` on this worker (a part already fused with these
    options is skipped by the binary); raises with its error line."""
    import json

    exe = resolve_binary(binary)
    host = os.uname().nodename
    if exe is None:
        raise RunError(
            f"part {k}/{n}: {binary} not found on {host}: pip install the cdsmvs_engine wheel on every worker"
        )
    out = part_file(Path(work), k, n)
    out.parent.mkdir(parents=True, exist_ok=True)
    cmd = [exe, "fuse", scene, "--work", work, "--part", f"{k}/{n}", "--out", str(out), *options]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RunError(f"part {k}/{n} on {host}: {error_line(proc.stderr, f'exit status {proc.returncode}')}")
    try:
        rec = json.loads((Path(work) / "parts" / f"part-{k}-of-{n}.json").read_text())
    except (OSError, ValueError) as e:
        raise RunError(f"part {k}/{n} on {host}: fuse exited 0 but its record is unreadable ({e})") from None
    return PartResult(
        part=f"{k}/{n}", host=host, points=int(rec["points"]), reference_views=int(rec["reference_views"]),
        margin=float(rec["margin"]), attempts=int(rec["attempts"]),
    )  # fmt: skip


def fuse_parts(
    client: object,
    binary: str,
    scene: Path,
    work: Path,
    out: Path,
    parts: int,
    fuse_options: Sequence[str],
    on_done: Callable[[PartResult, int, int], None] | None = None,
) -> list[PartResult]:
    """Fuse the store in ``parts`` Dask tasks (``fuse --part K/N`` on the workers), then merge the
    parts into ``out`` here (``fuse --merge N``: a streaming k-way merge, memory independent of the
    cloud; it also writes ``--sparse-out`` and ``--colmap-workspace`` when the options hold them).
    A task whose worker dies is run again by the scheduler; a part that finished is skipped."""
    from distributed import as_completed

    for own in PART_OWN:
        if any(o == own or o.startswith(own + "=") for o in fuse_options):
            raise RunError(f"fuse options: {own} is set by --fuse-parts (or not available with it); drop it")
    part_options, merge_only = split_merge_options(fuse_options)
    futures = [
        client.submit(  # type: ignore[attr-defined]
            run_part, binary, str(scene), str(work), k, parts, part_options,
            key=f"cdsmvs-fuse-part-{k}-of-{parts}-{work.name}", pure=False,
        )
        for k in range(parts)
    ]  # fmt: skip
    done: list[PartResult] = []
    for fut in as_completed(futures):
        res = fut.result()
        done.append(res)
        if on_done:
            on_done(res, len(done), parts)
    exe = resolve_binary(binary) or binary
    merge = ["--merge", str(parts), "--out", str(out)]
    cmd = [exe, "fuse", str(scene), "--work", str(work), *merge, *part_options, *merge_only]
    proc = subprocess.run(cmd, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RunError(f"merge: {error_line(proc.stderr, f'exit status {proc.returncode}')}")
    return sorted(done, key=lambda r: int(r.part.split("/")[0]))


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
    ap.add_argument("--fuse-parts", type=int, metavar="N",
                    help="fuse in N parts as Dask tasks on the workers, merged here "
                    "[default: one fuse here]")  # fmt: skip
    ap.add_argument("--binary", help="cdsmvs-run, the same path on every worker [default: each worker's own]")
    ap.add_argument("--connect-timeout", type=float, default=10.0, metavar="S",
                    help="seconds the scheduler has to answer [default: 10]")  # fmt: skip
    ap.add_argument("--worker-timeout", type=float, default=60.0, metavar="S",
                    help="seconds for the workers to start (--local) or be there (--scheduler) "
                    "[default: 60]")  # fmt: skip
    a = ap.parse_args(argv)
    try:
        import distributed  # noqa: F401
    except ImportError:
        print("error: dask.distributed is not installed: pip install 'cdsmvs[distributed]'", file=sys.stderr)
        return 1
    if a.fuse_parts is not None and a.fuse_parts < 1:
        print(f"error: --fuse-parts {a.fuse_parts}: need at least 1", file=sys.stderr)
        return 1
    if a.shards is not None and a.shards < 1:
        print(f"error: --shards {a.shards}: need at least 1", file=sys.stderr)
        return 1
    n_local = 2 if a.local is None else a.local
    most = max(1, 4 * (os.cpu_count() or 1))
    if not a.scheduler and not 1 <= n_local <= most:
        print(
            f"error: --local {n_local}: start between 1 and {most} worker processes (4 per core of this "
            f"machine); use --scheduler for a larger cluster",
            file=sys.stderr,
        )
        return 1
    for name, t in (("--connect-timeout", a.connect_timeout), ("--worker-timeout", a.worker_timeout)):
        if not t > 0:
            print(f"error: {name} {t}: must be a positive number of seconds", file=sys.stderr)
            return 1
    binary = find_binary(a.binary)
    scene, work, out = a.scene.resolve(), a.work.resolve(), a.out.resolve()
    try:
        # Here the bare name resolves as on a worker: PATH, then this interpreter's scripts folder.
        local = resolve_binary(binary) or binary
        check_binary(local)
        check_estimate_options(local, estimate_options)
        if a.scheduler:
            client = connect(a.scheduler, a.connect_timeout)
            cluster = None
            try:
                wait_for_workers(client, 1, a.worker_timeout, "--scheduler")
            except RunError:
                client.close()  # type: ignore[attr-defined]
                raise
        else:
            cluster, client = start_cluster(n_local, a.worker_timeout)
    except RunError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    try:
        shards = a.shards or default_shards(client)
        address = client.scheduler.address  # type: ignore[attr-defined]
        print(f"{shards} estimate tasks on {address}", file=sys.stderr)

        def progress(res: ShardResult, i: int, n: int) -> None:
            print(
                f"[{i}/{n}] shard {res.shard} on {res.host}: {res.estimated} estimated, "
                f"{res.skipped} skipped, {res.recomputed} recomputed, {res.done_elsewhere} done elsewhere",
                file=sys.stderr,
                flush=True,
            )

        try:
            build_store(client, scene, work, shards, estimate_options, binary, progress)
            if a.fuse_parts:

                def part_done(res: PartResult, i: int, n: int) -> None:
                    print(
                        f"[{i}/{n}] part {res.part} on {res.host}: {res.points} points from "
                        f"{res.reference_views} views",
                        file=sys.stderr,
                        flush=True,
                    )

                fuse_parts(
                    client, binary, scene, work, out, a.fuse_parts, shlex.split(a.fuse_options), part_done
                )
                n_points = ply_vertex_count(out)
                log = f"{a.fuse_parts} parts merged: {n_points} points written to {out}\n"
            else:
                log = fuse_store(binary, scene, work, out, shlex.split(a.fuse_options))
        except RuntimeError as e:  # RunError, and a task's error re-raised by Dask
            print(f"error: {e}", file=sys.stderr)
            return 1
        print(log, end="", file=sys.stderr)
    finally:
        client.close()  # type: ignore[attr-defined]
        if cluster is not None:
            cluster.close()  # type: ignore[attr-defined]
    return 0


if __name__ == "__main__":
    sys.exit(main())
