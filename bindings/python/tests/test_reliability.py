"""The module as a careless caller uses it: sizes that cannot fit, numbers out of range, names that
are paths, outputs over inputs, guessed depth ranges. Each ends in one of the module's errors (or a
warning), never an abort, an OverflowError or a file outside the folder given."""

from __future__ import annotations

import shutil
import subprocess
import sys
import warnings
from pathlib import Path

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


# ---- issue 34 ---------------------------------------------------------------------------------


def _pycolmap():
    try:
        import pycolmap
    except ImportError:
        pytest.skip("pycolmap is not installed (pip install pycolmap; it is in python/[dev])")
    return pycolmap


@pytest.fixture(scope="module")
def sfm_project(tmp_path_factory: pytest.TempPathFactory, cli_run) -> Path:
    """A COLMAP project as SfM leaves it: `images/` (the example's) and `sparse/0/` (a model of
    them: conftest's `--sparse-out`)."""
    root = tmp_path_factory.mktemp("sfm")
    shutil.copytree(EXAMPLE / "images", root / "images")
    shutil.copytree(cli_run.ply.parent / "sparse", root / "sparse" / "0")
    return root


def _files(folder) -> dict:
    return {p: p.read_bytes() for p in folder.rglob("*") if p.is_file()}


def test_from_pycolmap_outputs_never_replace_the_model_pycolmap_read(sfm_project, engine):
    pycolmap = _pycolmap()
    model = sfm_project / "sparse" / "0"
    rec = pycolmap.Reconstruction(str(model))
    scene = ce.Scene.from_pycolmap(rec, sfm_project / "images")
    before = _files(sfm_project)
    cloud = ce.fuse(scene, [engine.estimate(scene, i) for i in range(3)], disp_thresh=0.5)
    # Before the fix both overwrote the SfM model.
    with pytest.raises(ce.IoError, match="holds the input"):
        cloud.write_sparse_model(model, scene)
    for f in ("points3D.bin", "cameras.bin"):
        with pytest.raises(ce.IoError, match="overwrite the input"):
            cloud.write_ply(model / f)
    est = engine.estimate(scene, 0)
    with pytest.raises(ce.IoError, match="folder of images or masks"):
        est.write_depth_maps(sfm_project / "images")
    assert _files(sfm_project) == before
    cloud.write_sparse_model(sfm_project / "splat" / "sparse" / "0", scene)


def test_from_pycolmap_errors_name_the_users_model_not_a_temporary_copy(sfm_project, tmp_path):
    pycolmap = _pycolmap()
    project = tmp_path / "p"
    shutil.copytree(sfm_project / "sparse", project / "sparse")
    shutil.copytree(sfm_project / "images", project / "images")
    rec = pycolmap.Reconstruction(str(project / "sparse" / "0"))
    (project / "images" / "00000002.jpg").unlink()
    with pytest.raises(ce.Error) as e:
        ce.Scene.from_pycolmap(rec, project / "images")
    msg = str(e.value)
    assert "cdsmvs-pycolmap-" not in msg, msg
    assert str(project / "sparse" / "0") in msg and "00000002.jpg" in msg, msg


def test_the_same_view_twice_and_empty_clouds_are_refused_by_fuse(scene, engine):
    e0, e1 = engine.estimate(scene, 0), engine.estimate(scene, 1)
    # Before the fix the twice-given view agreed with itself: every point of it kept.
    with pytest.raises(ce.FusionError, match="given twice"):
        ce.fuse(scene, [e0, e1, engine.estimate(scene, 0)], disp_thresh=0.5)
    with pytest.raises(ce.FusionError, match="no point"):
        ce.fuse(scene, [e0, e1], disp_thresh=0.5, num_consistent=1, prob_thresholds=[1.0, 1.0, 1.0])


def test_cameras_that_are_no_lens_are_refused_at_once():
    ks, es = k_and_e()
    images = [np.zeros((64, 64, 3), np.uint8)] * 2
    for bad, says in [(1e300, "focal length"), (1e-9, "focal length")]:
        k = ks[0].copy()
        k[0, 0] = bad
        with pytest.raises(ce.Error, match=says):
            ce.Scene.from_arrays(images, [k, ks[1]], es, [(1.0, 2.0)] * 2)
    far = es[1].copy()
    far[0, 3] = 1e300
    with pytest.raises(ce.Error, match="from the origin"):
        ce.Scene.from_arrays(images, ks, [es[0], far], [(1.0, 2.0)] * 2)


@pytest.mark.parametrize(
    ("call", "argument"),
    [
        (lambda s: ce.Scene.from_pycolmap(s, EXAMPLE / "images", numdepth=2**40), "numdepth"),
        (lambda s: ce.Scene.from_pycolmap(s, EXAMPLE / "images", cache_mb=-1), "cache_mb"),
        (lambda s: ce.Scene.open(EXAMPLE).mask(2**64), "index"),
    ],
)
def test_more_integers_out_of_range_are_invalid_option_errors(call, argument, sfm_project):
    pycolmap = _pycolmap()
    rec = pycolmap.Reconstruction(str(sfm_project / "sparse" / "0"))
    with pytest.raises(ce.InvalidOptionError) as e:
        call(rec)
    assert "out of range" in str(e.value)
    assert any(argument in n for n in getattr(e.value, "__notes__", [])), e.value


def test_write_sparse_model_max_points_out_of_range(scene, engine):
    cloud = ce.fuse(scene, [engine.estimate(scene, i) for i in range(3)], disp_thresh=0.5)
    for bad in (-1, 2**70):
        with pytest.raises(ce.InvalidOptionError, match="out of range"):
            cloud.write_sparse_model("/nonexistent/sp", scene, max_points=bad)


def test_tiff_images_of_every_layout_read_as_their_pixels(tmp_path):
    tifffile = pytest.importorskip("tifffile")
    rng = np.random.default_rng(4)
    rgb8 = rng.integers(0, 256, (40, 56, 3), dtype=np.uint8)
    ks, es = k_and_e()
    cases = {
        "strips_none.tif": dict(data=rgb8),
        "strips_deflate.tif": dict(data=rgb8, compression="zlib"),
        "tiles_none.tif": dict(data=rgb8, tile=(16, 16)),
        "tiles_deflate.tif": dict(data=rgb8, tile=(16, 16), compression="zlib"),
        "rgb16_tiles.tif": dict(data=rgb8.astype(np.uint16) * 257, tile=(32, 32), compression="zlib"),
    }
    for name, kw in cases.items():
        folder = tmp_path / name / "images"
        folder.mkdir(parents=True)
        tifffile.imwrite(folder / "00000000.tif", photometric="rgb", **kw)
        tifffile.imwrite(folder / "00000001.tif", photometric="rgb", **kw)
        cams = tmp_path / name / "cams"
        cams.mkdir()
        for i in range(2):
            e, k = es[i], ks[i]
            text = "extrinsic\n" + "\n".join(" ".join(str(v) for v in row) for row in e)
            text += "\n\nintrinsic\n" + "\n".join(" ".join(str(v) for v in row) for row in k) + "\n\n1 0.01\n"
            (cams / f"{i:08}_cam.txt").write_text(text)
        scene = ce.Scene.open(tmp_path / name)
        assert np.array_equal(scene.image(0), rgb8), name


def test_decoding_an_image_the_memory_cannot_hold_is_an_error_not_an_abort(tmp_path):
    # An 8000x8000 PNG (small on disk) decoded with 150 MiB left under the address-space limit:
    # before the fix the child died of SIGABRT (`memory allocation of N bytes failed`).
    from PIL import Image

    root = tmp_path / "big"
    (root / "images").mkdir(parents=True)
    (root / "cams").mkdir()
    ks, es = k_and_e()
    for i in range(2):
        Image.new("RGB", (8000, 8000), (i * 40, 90, 200)).save(root / "images" / f"{i:08}.png")
        k = ks[i].copy()
        k[0, 0] = k[1, 1] = 8000.0
        k[0, 2] = k[1, 2] = 4000.0
        text = "extrinsic\n" + "\n".join(" ".join(str(v) for v in row) for row in es[i])
        text += "\n\nintrinsic\n" + "\n".join(" ".join(str(v) for v in row) for row in k) + "\n\n1 0.01\n"
        (root / "cams" / f"{i:08}_cam.txt").write_text(text)
    code = f"""
import resource
import cdsmvs_engine as ce
scene = ce.Scene.open({str(root)!r})
vm = next(int(l.split()[1]) for l in open("/proc/self/status") if l.startswith("VmSize:")) << 10
soft, hard = resource.getrlimit(resource.RLIMIT_AS)
resource.setrlimit(resource.RLIMIT_AS, (vm + (150 << 20), hard))
try:
    scene.image(0)
    print("decoded")
except ce.Error as e:
    print(type(e).__name__, "|", e)
resource.setrlimit(resource.RLIMIT_AS, (soft, hard))
print("then", scene.image(1).shape)
"""
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, f"the process ended with {proc.returncode}: {proc.stderr[-2000:]}"
    first, then = proc.stdout.splitlines()[:2]
    assert first.startswith("OutOfMemoryError |") and "00000000.png" in first, proc.stdout
    assert then == "then (8000, 8000, 3)", proc.stdout
