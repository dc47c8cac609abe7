"""The fused cloud as a COLMAP sparse model, read by pycolmap (PyPI, started here): from
``cdsmvs-run --sparse-out`` and from ``Cloud.write_sparse_model``; and ``Scene.from_pycolmap``."""

from __future__ import annotations

import os
from pathlib import Path
from types import ModuleType

import numpy as np
import pytest

import cdsmvs_engine as ce
from conftest import DISP_THRESH, EXAMPLE, CliRun, read_pfm


def _pycolmap() -> ModuleType:
    try:
        import pycolmap
    except ImportError:
        msg = "pycolmap is not installed (pip install pycolmap; it is in python/[dev])"
        if os.environ.get("CI") == "true":
            pytest.fail(msg)
        pytest.skip(msg)
    return pycolmap


def _pose(image: object) -> tuple[np.ndarray, np.ndarray]:
    """World-to-camera R, t of a pycolmap image (a property before pycolmap 3.13, a method since)."""
    cfw = image.cam_from_world  # type: ignore[attr-defined]
    if callable(cfw):
        cfw = cfw()
    return np.asarray(cfw.rotation.matrix()), np.asarray(cfw.translation)


@pytest.fixture(scope="module")
def sparse_run(cli_run: CliRun) -> Path:
    """conftest's `cdsmvs-run` on the example: `depth/`, `fused.ply` and the `--sparse-out` model
    `sparse/`."""
    return cli_run.ply.parent


def _ply_vertices(path: Path) -> int:
    head = path.read_bytes().split(b"end_header", 1)[0].decode()
    return next(int(line.split()[2]) for line in head.splitlines() if line.startswith("element vertex"))


def test_pycolmap_reads_sparse_out_and_tracks_point_at_agreeing_depths(sparse_run: Path) -> None:
    pycolmap = _pycolmap()
    rec = pycolmap.Reconstruction(str(sparse_run / "sparse"))
    n_points = _ply_vertices(sparse_run / "fused.ply")
    assert len(rec.images) == 7
    assert len(rec.cameras) == 7
    assert len(rec.points3D) == n_points > 1000
    assert _ply_vertices(sparse_run / "sparse" / "points3D.ply") == n_points
    depth = {}
    rel = []
    for point in rec.points3D.values():
        xyz = np.asarray(point.xyz)
        elements = point.track.elements
        assert len(elements) >= 3  # the reference and num_consistent (2) agreeing views
        for el in elements:
            image = rec.images[el.image_id]
            cam = rec.cameras[image.camera_id]
            stem = Path(image.name).stem
            if stem not in depth:
                depth[stem] = read_pfm(sparse_run / "depth" / f"{stem}.pfm")
            d = depth[stem]
            # Pixels are written at the image's size; the depth maps are at the network's.
            s = d.shape[1] / cam.width
            x, y = np.asarray(image.points2D[el.point2D_idx].xy) * s
            px, py = int(round(x)), int(round(y))
            assert 0 <= px < d.shape[1] and 0 <= py < d.shape[0]
            r, t = _pose(image)
            z = (r @ xyz + t)[2]
            rel.append(abs(d[py, px] - z) / z)
    rel_a = np.asarray(rel)
    print(
        f"{len(rec.points3D)} points, {len(rel_a)} track elements; relative depth gap p50 "
        f"{np.median(rel_a):.2e} p99 {np.quantile(rel_a, 0.99):.2e} max {rel_a.max():.2e}"
    )
    # The point is the mean of its track's pixels, each within 0.5 px of disparity of the reference.
    assert np.quantile(rel_a, 0.99) < 0.01
    assert rel_a.max() < 0.05


def test_cloud_write_sparse_model_equals_the_command(
    sparse_run: Path, scene: ce.Scene, estimates: list[ce.Estimate], tmp_path: Path
) -> None:
    pycolmap = _pycolmap()
    cloud = ce.fuse(scene, estimates, disp_thresh=DISP_THRESH)
    offsets = cloud.track_offsets
    assert offsets.shape == (len(cloud) + 1,) and offsets[-1] == cloud.track_elements.shape[0]
    assert np.array_equal(cloud.track_elements[offsets[:-1], :], cloud.origins[:, :3])
    images, points, observations = cloud.write_sparse_model(tmp_path / "sp", scene)
    assert (images, points, observations) == (7, len(cloud), int(offsets[-1]))
    for f in ["cameras.bin", "images.bin", "points3D.bin", "points3D.ply"]:
        assert (tmp_path / "sp" / f).read_bytes() == (sparse_run / "sparse" / f).read_bytes(), f
    rec = pycolmap.Reconstruction(str(tmp_path / "sp"))
    assert len(rec.points3D) == len(cloud)
    # A budget: exactly that many points.
    cloud.write_sparse_model(tmp_path / "small", scene, max_points=500)
    assert len(pycolmap.Reconstruction(str(tmp_path / "small")).points3D) == 500
    with pytest.raises(ce.InvalidOptionError, match="sparse-max-points"):
        cloud.write_sparse_model(tmp_path / "zero", scene, max_points=0)


def test_scene_from_pycolmap(sparse_run: Path, scene: ce.Scene, engine: ce.Engine) -> None:
    pycolmap = _pycolmap()
    rec = pycolmap.Reconstruction(str(sparse_run / "sparse"))
    s = ce.Scene.from_pycolmap(rec, EXAMPLE / "images")
    assert len(s) == len(scene)
    for a, b in zip(s.views, scene.views, strict=True):
        assert Path(a.image_path).name == Path(b.image_path).name
        assert (a.width, a.height) == (b.width, b.height)
        np.testing.assert_allclose(a.K, b.K, rtol=1e-9)
        np.testing.assert_allclose(a.world_to_camera, b.world_to_camera, atol=1e-9)
    # Depth ranges come from the model's points: the depth map agrees with the MVSNet scene's.
    mine = engine.estimate(s, 0).depth
    ref = engine.estimate(scene, 0).depth
    ok = (mine > 0) & (ref > 0)
    assert np.median(np.abs(mine[ok] - ref[ok]) / ref[ok]) < 0.02
    with pytest.raises(ce.InvalidDataError, match="pycolmap.Reconstruction"):
        ce.Scene.from_pycolmap("not a model", EXAMPLE / "images")
    with pytest.raises(ce.InvalidDataError, match="does not exist"):
        ce.Scene.from_pycolmap(rec, EXAMPLE / "no-such-folder")
