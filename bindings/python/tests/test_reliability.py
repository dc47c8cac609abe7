"""The module as a careless caller uses it: sizes that cannot fit, numbers out of range, names that
are paths, outputs over inputs, guessed depth ranges. Each ends in one of the module's errors (or a
warning), never an abort, an OverflowError or a file outside the folder given."""

from __future__ import annotations

import shutil
import subprocess
import sys
import warnings

import numpy as np
import pytest

import cdsmvs_engine as ce
from conftest import EXAMPLE, MODELS


def k_and_e(n: int = 2, baseline: float = 1.0):
    k = np.array([[100.0, 0, 32], [0, 100, 32], [0, 0, 1]])
    es = []
    for i in range(n):
        e = np.eye(4)
        e[0, 3] = -baseline * i
        es.append(e)
    return [k] * n, es


def test_sizes_the_memory_cannot_hold_are_an_error_in_the_process_not_an_abort():
    # In a child process: before the fix it died of SIGABRT (`memory allocation of N bytes failed`)
    # or the OOM killer, which would take pytest with it.
    code = f"""
import cdsmvs_engine as ce
scene = ce.Scene.open({str(EXAMPLE)!r})
engine = ce.Engine({str(MODELS)!r}, views=3, size=(64000, 64000), backend="native")
try:
    engine.estimate(scene, 0)
except ce.Error as e:
    print(type(e).__name__, "|", e)
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"the process ended with {proc.returncode}: {proc.stderr[-2000:]}"
    assert "would need about" in proc.stdout and "GiB" in proc.stdout, proc.stdout + proc.stderr
    assert proc.stdout.startswith("InvalidOptionError"), proc.stdout


def test_memory_the_process_already_holds_is_an_out_of_memory_error_not_an_abort():
    # The limit check sees the address-space limit, not what the interpreter already holds: here
    # 4 GiB of untouched mappings stand for it, with 150 MiB left under the limit. The engine asks
    # the system for a depth map's buffers before allocating them (before the fix: SIGABRT), and
    # stays usable once the memory is back.
    code = f"""
import mmap, resource
import cdsmvs_engine as ce
scene = ce.Scene.open({str(EXAMPLE)!r})
engine = ce.Engine({str(MODELS)!r}, views=3, size=(1536, 1152), backend="native", lean_memory=False)
held = mmap.mmap(-1, 4 << 30)
vm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmSize:")) << 10
soft, hard = resource.getrlimit(resource.RLIMIT_AS)
resource.setrlimit(resource.RLIMIT_AS, (vm + (150 << 20), hard))
try:
    engine.estimate(scene, 0)
    print("no error")
except ce.Error as e:
    print(type(e).__name__, "|", e)
held.close()
resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
print("then", engine.estimate(scene, 0).depth.shape)
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, f"the process ended with {proc.returncode}: {proc.stderr[-2000:]}"
    first, then = proc.stdout.splitlines()[:2]
    want = "OutOfMemoryError | out of memory: the depth map of view 0 at 1536x1152"
    assert first.startswith(want), proc.stdout
    assert "--lean-memory" in first, first
    assert then.startswith("then ("), proc.stdout


@pytest.mark.parametrize(
    ("call", "argument"),
    [
        (lambda: ce.Engine(MODELS, views=2**70), "views"),
        (lambda: ce.Engine(MODELS, views=-1), "views"),
        (lambda: ce.Engine(MODELS, size=(2**40, 64)), "size"),
        (lambda: ce.Engine(MODELS, max_size=2**33), "max_size"),
        (lambda: ce.Engine(MODELS, interval_scale=10**400), "interval_scale"),
        (lambda: ce.Engine(MODELS, ndepths=(48, 32, -8)), "ndepths"),
        (lambda: ce.Scene.open(EXAMPLE, numdepth=2**32), "numdepth"),
        (lambda: ce.Scene.open(EXAMPLE, cache_mb=-1), "cache_mb"),
        (lambda: ce.Scene.open(EXAMPLE).image(2**64), "index"),
    ],
)
def test_integers_out_of_range_are_the_modules_errors_not_overflow_error(call, argument):
    with pytest.raises(ce.Error) as e:
        call()
    assert isinstance(e.value, ce.InvalidOptionError), type(e.value)
    assert "out of range" in str(e.value)
    notes = getattr(e.value, "__notes__", [])
    assert any(argument in n for n in notes), notes


def test_fusion_numbers_out_of_range():
    ks, es = k_and_e()
    with pytest.raises(ce.InvalidOptionError):
        ce.fuse(ce.Scene.from_arrays([np.zeros((64, 64, 3), np.uint8)] * 2, ks, es, [(1.0, 2.0)] * 2), [],
                num_consistent=2**65)  # fmt: skip


@pytest.mark.parametrize("name", ["../x", "a/b", "/tmp/abs", "", ".", "..", ".hidden", "a\\b", "x\0y"])
def test_view_names_must_be_plain_file_names(name):
    ks, es = k_and_e()
    with pytest.raises(ce.InvalidDataError, match=r"names\[1\]"):
        images = [np.zeros((64, 64, 3), np.uint8)] * 2
        ce.Scene.from_arrays(images, ks, es, [(1.0, 2.0)] * 2, names=["ok", name])


def test_a_name_that_is_a_path_writes_nothing_outside_the_folder(tmp_path):
    engine = ce.Engine(MODELS, views=2, size=(64, 64), backend="native")
    ks, es = k_and_e(baseline=0.1)
    rng = np.random.default_rng(0)
    images = [rng.integers(0, 255, (64, 64, 3), dtype=np.uint8) for _ in range(2)]
    scene = ce.Scene.from_arrays(images, ks, es, [(1.0, 3.0)] * 2, names=["a-1", "b_2.v"])
    est = engine.estimate(scene, 0)
    out = tmp_path / "depth"
    est.write_depth_maps(out)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["depth"]


def test_guessed_depth_ranges_are_warned_about_and_bounded_by_the_baseline():
    # Two nearly parallel cameras 0.1 apart looking down +z: their frustums overlap out to
    # infinity; before the fix the guess reached 1000x the baseline (two orders of magnitude past
    # any depth these views can triangulate).
    ks, es = k_and_e(baseline=0.1)
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        scene = ce.Scene.from_arrays([np.zeros((64, 64, 3), np.uint8)] * 2, ks, es)
    msgs = [str(w.message) for w in caught if issubclass(w.category, UserWarning)]
    assert any("depth_ranges not given" in m for m in msgs), msgs
    bound = 0.1 / np.tan(np.radians(2.0))
    for v in scene.views:
        near, far = v.depth_range[0], v.depth_range[2]
        assert far is not None and near < far <= bound * 1.0001, (near, far, bound)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ce.Scene.from_arrays([np.zeros((64, 64, 3), np.uint8)] * 2, ks, es, [(1.0, 2.0)] * 2)


def test_writers_refuse_to_overwrite_the_scenes_inputs(tmp_path):
    scene_dir = tmp_path / "scene"
    shutil.copytree(EXAMPLE, scene_dir)
    scene = ce.Scene.open(scene_dir)
    engine = ce.Engine(MODELS, views=3, size=(128, 128), backend="native")
    ests = [engine.estimate(scene, i) for i in range(3)]
    cloud = ce.fuse(scene, ests, disp_thresh=0.5)
    before = {p: p.read_bytes() for p in scene_dir.rglob("*") if p.is_file()}
    image = scene_dir / "images" / "00000000.jpg"
    for target in (image, scene_dir / "cams" / "00000001_cam.txt", scene_dir / "pair.txt"):
        with pytest.raises(ce.IoError) as e:
            cloud.write_ply(target)
        assert str(target) in str(e.value) and "overwrite the input" in str(e.value)
    # Depth maps named after the views, written into the images folder of PNG inputs, would
    # replace them (NAME.png): refused before anything is written.
    png_scene = tmp_path / "png"
    shutil.copytree(EXAMPLE, png_scene)
    from PIL import Image

    # `0.png` with `00000000_cam.txt`: view 0 is named "0", its depth maps 0.pfm, 0.png, ..
    for jpg in (png_scene / "images").glob("*.jpg"):
        Image.open(jpg).save(jpg.with_name(f"{int(jpg.stem)}.png"))
        jpg.unlink()
    pscene = ce.Scene.open(png_scene)
    est = engine.estimate(pscene, 0)
    assert est.name == "0"
    pbefore = {p: p.read_bytes() for p in (png_scene / "images").iterdir()}
    with pytest.raises(ce.IoError, match="overwrite the input"):
        est.write_depth_maps(png_scene / "images")
    assert {p: p.read_bytes() for p in (png_scene / "images").iterdir()} == pbefore
    assert {p: p.read_bytes() for p in scene_dir.rglob("*") if p.is_file()} == before
    cloud.write_ply(tmp_path / "fused.ply")
