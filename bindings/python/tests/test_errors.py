"""Bad input raises `ValueError`/`OSError` subclasses carrying the engine's message: the text
`cdsmvs-run` prints after ``error:`` for the same input."""

from __future__ import annotations

import errno
import os
import shutil
import subprocess

import numpy as np
import pytest

import cdsmvs_engine as ce
from conftest import EXAMPLE, MODELS, cdsmvs_run


def cli_error(*args: str) -> str:
    """What `cdsmvs-run` prints after ``error: `` for these arguments."""
    env = dict(os.environ)
    ort = ce.find_onnxruntime()
    if ort:
        env["ORT_DYLIB_PATH"] = ort
    cmd = [str(cdsmvs_run()), *args, "-q"]
    done = subprocess.run(cmd, capture_output=True, text=True, env=env, timeout=300)
    assert done.returncode != 0
    line = next(x for x in done.stderr.splitlines() if x.startswith("error: "))
    return line.removeprefix("error: ")


def test_hierarchy():
    assert issubclass(ce.InvalidOptionError, ValueError) and issubclass(ce.InvalidDataError, ValueError)
    assert issubclass(ce.ModelError, ValueError) and issubclass(ce.FusionError, ValueError)
    assert issubclass(ce.IoError, OSError) and issubclass(ce.OnnxRuntimeError, RuntimeError)
    for cls in (ce.InvalidOptionError, ce.InvalidDataError, ce.ModelError, ce.IoError, ce.OnnxRuntimeError):
        assert issubclass(cls, ce.Error)


def test_missing_scene(tmp_path):
    missing = tmp_path / "nowhere"
    with pytest.raises(ce.InvalidDataError) as e:
        ce.Scene.open(missing)
    assert str(e.value) == f"{missing}: does not exist; give a scene folder"
    assert str(e.value) == cli_error(str(missing))


def test_bad_cam_file(tmp_path):
    broken = tmp_path / "scene"
    shutil.copytree(EXAMPLE, broken)
    cam = broken / "cams" / "00000002_cam.txt"
    lines = cam.read_text().splitlines()
    lines[2] = "0.3 0.2 oops 0.2"
    cam.write_text("\n".join(lines) + "\n")
    with pytest.raises(ValueError) as e:
        ce.Scene.open(broken)
    assert isinstance(e.value, ce.InvalidDataError)
    assert e.value.path == str(cam) and e.value.line == 3
    assert str(e.value).startswith(f"{cam}:3: ")
    assert str(e.value) == cli_error(str(broken), "--models", str(MODELS))


def test_invalid_option():
    with pytest.raises(ValueError) as e:
        ce.Engine(MODELS, views=1)
    assert isinstance(e.value, ce.InvalidOptionError)
    assert (e.value.option, e.value.value) == ("views", "1")
    assert str(e.value) == "invalid option views = 1: needs the reference and at least one source view"
    assert str(e.value) == cli_error(str(EXAMPLE), "--views", "1")
    with pytest.raises(ce.InvalidOptionError, match="both sides must be positive multiples of 64"):
        ce.Engine(MODELS, size=(100, 64))
    with pytest.raises(ce.InvalidOptionError, match="exclude each other"):
        ce.Engine(MODELS, size=(64, 64), pad=True)
    with pytest.raises(TypeError):
        ce.Engine(MODELS, view=3)  # a misspelt option is not ignored


def test_missing_models(tmp_path):
    with pytest.raises(ce.ModelError) as e:
        ce.Engine(tmp_path)
    assert str(e.value).startswith(f"{tmp_path / 'manifest.json'}: ")
    assert str(e.value) == cli_error(str(EXAMPLE), "--models", str(tmp_path))


def test_image_gone_is_an_os_error(tmp_path, engine):
    copy = tmp_path / "scene"
    shutil.copytree(EXAMPLE, copy)
    scene = ce.Scene.open(copy)
    gone = copy / "images" / "00000000.jpg"
    gone.unlink()
    with pytest.raises(OSError) as e:
        engine.estimate(scene, 0)
    assert isinstance(e.value, ce.IoError)
    assert e.value.errno == errno.ENOENT and e.value.filename == str(gone)
    assert str(e.value) == f"{gone}: No such file or directory (os error 2)"


def test_unwritable_outputs(tmp_path, scene, estimates):
    blocker = tmp_path / "file"
    blocker.write_text("")
    with pytest.raises(OSError) as e:
        estimates[0].write_depth_maps(blocker / "depth")
    assert isinstance(e.value, ce.IoError) and e.value.errno == errno.ENOTDIR
    cloud = ce.fuse(scene, estimates[:2], num_consistent=1, disp_thresh=0.5)
    with pytest.raises(OSError):
        cloud.write_ply(tmp_path / "no" / "such" / "folder" / "x.ply")
    assert not list(tmp_path.rglob("*.tmp")) and not list(tmp_path.rglob(".x.ply*"))


def test_bad_reference(engine, scene):
    with pytest.raises(ce.InvalidDataError, match="view index 99 is not in the scene"):
        engine.estimate(scene, 99)
    with pytest.raises(ce.InvalidDataError, match="no view named"):
        engine.estimate(scene, "nope")


def test_fusion_options(scene, estimates):
    with pytest.raises(ce.InvalidOptionError, match="--disp-thresh"):
        ce.fuse(scene, estimates[:2], disp_thresh=-1.0)
    with pytest.raises(ce.InvalidOptionError, match="consistency-fusion option"):
        ce.fuse(scene, estimates[:2], min_views=2)
    with pytest.raises(ce.InvalidOptionError, match="method"):
        ce.fuse(scene, estimates[:2], method="poisson")
    other = ce.Scene.from_arrays(
        [np.zeros((64, 64, 3), np.uint8)] * 2,
        [np.eye(3)] * 2,
        [np.eye(4)] * 2,
        [(1, 2)] * 2,
        names=["a", "b"],
    )
    with pytest.raises(ce.InvalidDataError, match="not of a view of this scene"):
        ce.fuse(other, estimates[:2])


def k_and_e(n: int = 2):
    k = np.array([[100.0, 0, 32], [0, 100, 32], [0, 0, 1]])
    e = np.eye(4)
    return [k] * n, [e] * n


@pytest.mark.parametrize(
    ("change", "message"),
    [
        (lambda a: a.update(images=[np.zeros((64, 64, 3), np.float32)] * 2), "uint8 array, got dtype"),
        (lambda a: a.update(images=[np.zeros((64, 64), np.uint8)] * 2), "expected an HxWx3 RGB image"),
        (lambda a: a.update(images=[np.zeros((64, 64, 3), np.uint8)]), "at least 2 views"),
        (lambda a: a.update(intrinsics=[np.eye(4)] * 2), "expected a 3x3 matrix"),
        (lambda a: a.update(intrinsics=[-np.eye(3)] * 2), "focal lengths"),
        (lambda a: a.update(extrinsics=[np.eye(4) * 2] * 2), "last row must be"),
        (lambda a: a.update(extrinsics=[np.diag([2.0, 1, 1, 1])] * 2), "is not a rotation"),
        (lambda a: a.update(extrinsics=[np.full((4, 4), np.nan)] * 2), "not a finite number"),
        (lambda a: a.update(depth_ranges=[(2.0, 1.0)] * 2), "needs 0 < near < far"),
        (lambda a: a.update(depth_ranges=[(1.0, 2.0)]), "2 images but 1 depth ranges"),
        (lambda a: a.update(pairs=[[0], [0]]), "pairs[0]: source 0 is the view itself"),
        (lambda a: a.update(pairs=[[5], [0]]), "is not a view index"),
        (lambda a: a.update(names=["x", "x"]), "names two views"),
    ],
)
def test_bad_arrays(change, message):
    ks, es = k_and_e()
    args = {
        "images": [np.zeros((64, 64, 3), np.uint8)] * 2,
        "intrinsics": ks,
        "extrinsics": es,
        "depth_ranges": [(1.0, 2.0)] * 2,
    }
    change(args)
    with pytest.raises(ce.InvalidDataError) as e:
        ce.Scene.from_arrays(**args)
    assert message in str(e.value)
    assert isinstance(e.value, ValueError)


def test_bad_scene_options():
    with pytest.raises(ce.InvalidOptionError, match="depth_margin"):
        ce.Scene.open(EXAMPLE, kind="colmap", depth_margin=2.0)
    with pytest.raises(ce.InvalidOptionError, match="kind"):
        ce.Scene.open(EXAMPLE, kind="bundler")
