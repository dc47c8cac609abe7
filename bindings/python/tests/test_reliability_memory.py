"""Issue 34, item 8: an embedding process near its memory limit gets ``OutOfMemoryError`` (a
``MemoryError``) from resizing, from the estimate's output arrays and from fusion, never an abort.

Each case runs in a child process under an address-space limit (``RLIMIT_AS``) set a little above
what the child already maps: the allocation of the stage under test is refused by the system.
Before the fix these allocations were Rust's infallible ones: the child died of SIGABRT
(``memory allocation of N bytes failed``) and would have taken pytest with it."""

from __future__ import annotations

import subprocess
import sys

from conftest import EXAMPLE, MODELS

# What the child runs first: the limit helpers. `limited(margin)` lets the process map `margin`
# bytes more than it maps now; `unlimited()` gives the old limit back.
PRELUDE = """
import resource
import numpy as np
import cdsmvs_engine as ce
SOFT, HARD = resource.getrlimit(resource.RLIMIT_AS)

def vm():
    return next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmSize:")) << 10

def limited(margin):
    resource.setrlimit(resource.RLIMIT_AS, (vm() + margin, HARD))

def unlimited():
    resource.setrlimit(resource.RLIMIT_AS, (SOFT, HARD))

def attempt(label, call):
    try:
        call()
        print(label, "ok")
    except ce.Error as e:
        print(label, type(e).__name__, "|", str(e).replace(chr(10), " "))
    finally:
        unlimited()
"""


def run_child(body: str, timeout: int = 600) -> list[str]:
    proc = subprocess.run(
        [sys.executable, "-c", PRELUDE + body], capture_output=True, text=True, timeout=timeout
    )
    # A signal (SIGABRT: -6) or a Python traceback is the failure this file is about.
    assert proc.returncode == 0, f"the process ended with {proc.returncode}: {proc.stderr[-3000:]}"
    return proc.stdout.splitlines()


def test_resizing_the_images_is_an_out_of_memory_error_not_an_abort():
    # The example's images resized up to 3072x2304 (81 MiB of floats a view) with 60 MiB left.
    # The engine's memory check passes (it sees the machine's memory, about 3.3 GiB are needed,
    # not what the process holds), so the resize itself is what the system refuses.
    lines = run_child(f"""
scene = ce.Scene.open({str(EXAMPLE)!r})
scene.image(0)
engine = ce.Engine({str(MODELS)!r}, views=3, size=(3072, 2304), backend="native")
limited(60 << 20)
attempt("estimate", lambda: engine.estimate(scene, 0))
small = ce.Engine({str(MODELS)!r}, views=3, size=(128, 128), backend="native")
print("then", small.estimate(scene, 0).depth.shape)
""")
    first, then = lines[:2]
    assert first.startswith("estimate OutOfMemoryError | out of memory: view "), lines
    assert "resizing an image to 3072x2304 (3 float channels) needs about 81 MiB" in first, first
    assert "--max-size" in first, first
    assert then == "then (128, 128)", lines


def test_the_estimates_output_arrays_are_out_of_memory_errors_not_aborts():
    # An estimate at 1024x768: its arrays copied back from numpy (7.3 MiB, for `fuse` and
    # `confidence_full`) and its stage-1 confidence resized to the depth map's grid (3 MiB more),
    # from 1 MiB to 32 MiB left: with 1 MiB the first copy is refused, with 32 all fit, and every
    # limit between ends in one or the other.
    lines = run_child(f"""
scene = ce.Scene.open({str(EXAMPLE)!r})
engine = ce.Engine({str(MODELS)!r}, views=3, size=(1024, 768), backend="native")
ests = [engine.estimate(scene, i) for i in range(3)]
for mb in (1, 2, 4, 6, 8, 9, 10, 12, 16, 32):
    limited(mb << 20)
    attempt(f"confidence {{mb}}", lambda: ests[0].confidence_full(0))
limited(1 << 20)
attempt("fuse", lambda: ce.fuse(scene, ests, num_consistent=1))
print("then", ests[0].confidence_full(0).shape, len(ce.fuse(scene, ests, num_consistent=1).points) > 0)
""")
    outcomes = [line.split(" ", 2)[2] for line in lines if line.startswith("confidence ")]
    assert len(outcomes) == 10, lines
    want = "OutOfMemoryError | out of memory: the depth of the estimate of view 0 needs about 3 MiB"
    assert outcomes[0].startswith(want), lines
    stage = "OutOfMemoryError | out of memory: the stage 1 confidence of view 0 at 1024x768 needs about 3 MiB"
    for o in outcomes:
        assert o == "ok" or o.startswith(want[:62]) or o.startswith(stage), lines
    assert outcomes[-1] == "ok", lines
    fuse, then = lines[-2:]
    assert fuse.startswith("fuse OutOfMemoryError | out of memory: the depth of the estimate of view "), lines
    assert then == "then (768, 1024) True", lines


def test_fusion_under_any_limit_is_a_cloud_or_an_out_of_memory_error():
    # `fuse` of three 1024x768 estimates from 0 to 96 MiB above what the process holds: its copies
    # of the estimates, the fusion views (depths and confidences at full size), then the library's
    # fusion (the packed texels, the used-marks, the points). Each call ends in a cloud or in the
    # named error, the process goes on, and some limits land in the library's fusion itself (before
    # the fix: an abort there; the module asked for 64 bytes a pixel up front instead).
    lines = run_child(f"""
scene = ce.Scene.open({str(EXAMPLE)!r})
engine = ce.Engine({str(MODELS)!r}, views=3, size=(1024, 768), backend="native")
ests = [engine.estimate(scene, i) for i in range(3)]
for mb in (0, 8, 16, 24, 32, 40, 44, 48, 52, 56, 60, 64, 72, 80, 96, 1024):
    limited(mb << 20)
    attempt(f"fuse {{mb}}", lambda: ce.fuse(scene, ests, num_consistent=1))
""")
    outcomes = [line.split(" ", 2)[2] for line in lines if line.startswith("fuse ")]
    assert len(outcomes) == 16, lines
    for o in outcomes:
        assert o == "ok" or o.startswith("OutOfMemoryError | out of memory: "), lines
    assert outcomes[0] != "ok" and outcomes[-1] == "ok", lines
    in_fusion = ("fusing a depth map of 1024x768", "the used-marks of", "the fused cloud of", "fusing view")
    assert any(any(f in o for f in in_fusion) for o in outcomes), lines
