"""The module gives the numbers `cdsmvs-run` gives, builds scenes from arrays, releases the GIL."""

from __future__ import annotations

import shutil
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from PIL import Image

import cdsmvs_engine as ce
from conftest import DISP_THRESH, EXAMPLE, MODELS, SIZE, VIEWS, CliRun, read_pfm


def test_depth_bit_identical_to_cdsmvs_run(cli_run: CliRun, scene: ce.Scene, estimates: list[ce.Estimate]):
    assert len(estimates) == len(scene) == 7
    for est in estimates:
        # cdsmvs-run names depth files by the image's stem (00000003.pfm for 00000003.jpg).
        stem = scene.views[est.reference].image_path.stem
        ref = read_pfm(cli_run.depth_dir / f"{stem}.pfm")
        assert est.depth.dtype == np.float32 and est.depth.shape == (SIZE[1], SIZE[0])
        assert np.array_equal(est.depth, ref), f"view {est.name}: depth differs from cdsmvs-run's"
        for s, conf in enumerate(est.confidences):
            cref = read_pfm(cli_run.depth_dir / f"{stem}_conf{s + 1}.pfm")
            assert np.array_equal(conf, cref), f"view {est.name}: stage {s + 1} confidence differs"


def test_fused_ply_identical_to_cdsmvs_run(cli_run: CliRun, scene: ce.Scene, estimates, tmp_path):
    cloud = ce.fuse(scene, estimates, disp_thresh=DISP_THRESH)
    assert len(cloud) > 1000
    assert cloud.points.shape == cloud.normals.shape == cloud.colors.shape == (len(cloud), 3)
    assert cloud.points.dtype == np.float32 and cloud.colors.dtype == np.uint8
    assert cloud.origins.shape == (len(cloud), 4)
    assert np.all(cloud.origins[:, 0] < len(estimates))
    norms = np.linalg.norm(cloud.normals, axis=1)
    assert np.all((np.abs(norms - 1) < 1e-4) | (norms == 0))
    cloud.write_ply(tmp_path / "fused.ply")
    assert (tmp_path / "fused.ply").read_bytes() == cli_run.ply.read_bytes()
    ce.write_ply_points(tmp_path / "arrays.ply", cloud.points, cloud.normals, cloud.colors)
    assert (tmp_path / "arrays.ply").read_bytes() == cli_run.ply.read_bytes()
    assert "gipuma fusion" in cloud.summary


def test_estimate_arrays_are_handed_over_not_copied(estimates):
    est = estimates[0]
    # An array numpy copied would own its data; these live in the engine's buffer, kept by `base`.
    for a in [est.depth, est.colors, *est.confidences, *est.stage_depths]:
        assert not a.flags.owndata and a.base is not None and not isinstance(a.base, np.ndarray)
    assert est.depth is est.depth  # the same array each time, not a fresh conversion
    assert est.colors.shape == (SIZE[1], SIZE[0], 3)
    assert est.K.shape == (3, 3) and est.world_to_camera.shape == (4, 4)
    lo, hi = est.depth_range
    valid = est.depth[est.depth > 0]
    assert valid.size > 0.9 * est.depth.size and lo <= valid.min() and valid.max() <= hi
    assert est.view_indices[0] == est.reference == 0 and len(est.view_indices) == VIEWS
    assert est.timings["total"] > 0
    assert est.confidence_full(2).shape == est.depth.shape


def test_edited_depth_is_fused_as_edited(scene, estimates):
    full = ce.fuse(scene, estimates[:3], disp_thresh=DISP_THRESH, num_consistent=1)
    emptied = estimates[0].depth.copy()
    estimates[0].depth[...] = 0
    try:
        cut = ce.fuse(scene, estimates[:3], disp_thresh=DISP_THRESH, num_consistent=1)
    finally:
        estimates[0].depth[...] = emptied
    assert 0 < len(cut) < len(full)
    assert not np.any(cut.origins[:, 0] == 0)


def _in_memory(scene: ce.Scene, images: list[np.ndarray], **extra: object) -> ce.Scene:
    """``scene`` again through ``Scene.from_arrays``: its cameras, depth ranges, names and pairs."""
    views = scene.views
    return ce.Scene.from_arrays(
        images,
        [v.K for v in views],
        [v.world_to_camera for v in views],
        [(v.depth_range[0], v.depth_range[2]) for v in views],
        names=[v.name for v in views],
        pairs=[[j for j, _ in p] for p in scene.pairs],
        **extra,
    )


def test_scene_from_arrays_gives_the_same_depth(engine: ce.Engine, scene: ce.Scene, estimates):
    views = scene.views
    images = [scene.image(i) for i in range(len(scene))]
    assert images[0].shape == (views[0].height, views[0].width, 3) and images[0].dtype == np.uint8
    memory = _in_memory(scene, images)
    assert memory.in_memory and len(memory) == len(scene) and memory.views[0].image_path is None
    for i in (0, 4):
        est = engine.estimate(memory, i)
        assert np.array_equal(est.depth, estimates[i].depth), f"view {i}: in-memory depth differs"
    # Float K and lists work; ranges and sources come from the geometry when not given.
    geometric = ce.Scene.from_arrays(
        images[:4], [v.K.tolist() for v in views[:4]], [v.world_to_camera for v in views[:4]]
    )
    assert all(v.depth_range is not None for v in geometric.views)
    assert all(len(p) == 3 for p in geometric.pairs)
    est = engine.estimate(geometric, "0")
    assert est.name == "0" and np.count_nonzero(est.depth) > 0.9 * est.depth.size


def test_estimate_releases_the_gil(engine, scene):
    ticks = 0
    stop = threading.Event()

    def count():
        nonlocal ticks
        while not stop.is_set():
            ticks += 1
            time.sleep(0.005)

    t = threading.Thread(target=count)
    engine.estimate(scene, 1)  # warm: the images of view 1 are cached after this
    t.start()
    before = ticks
    start = time.perf_counter()
    engine.estimate(scene, 1)
    elapsed = time.perf_counter() - start
    during = ticks - before
    stop.set()
    t.join()
    # Holding the GIL, the counting thread would not run at all during the estimate.
    assert during >= 10, f"{during} ticks in {elapsed:.2f} s"


def test_two_threads_share_one_engine(engine, scene, estimates):
    results: dict[int, np.ndarray] = {}

    def run(i):
        results[i] = engine.estimate(scene, i).depth

    threads = [threading.Thread(target=run, args=(i,)) for i in (2, 3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    for i in (2, 3):
        assert np.array_equal(results[i], estimates[i].depth)


def test_engine_options_and_views(engine, scene):
    o = engine.options
    assert o["views"] == VIEWS and o["size"] == SIZE and o["ndepths"] == [48, 32, 8]
    assert o["backend"] == "auto" and engine.backend in ("native", "onnx")
    v = scene.views[3]
    assert (v.index, v.name, v.width, v.height) == (3, "3", 640, 512)
    assert v.image_path.name == "00000003.jpg"
    assert scene.index("3") == 3 and scene.volume is None
    assert len(scene.pairs[3]) >= VIEWS - 1


def test_consistency_fusion_runs(scene, estimates):
    cloud = ce.fuse(scene, estimates, method="consistency", min_views=1, rel_depth=0.02, reproj_px=2.0)
    assert len(cloud) > 0 and cloud.summary.startswith("consistency fusion")


def test_uncached_scene_and_depth_files(tmp_path):
    # A scene without an image cache, an engine with the defaults spelled out: the same numbers.
    s = ce.Scene.open(EXAMPLE, kind="mvsnet", cache_mb=0)
    e = ce.Engine(str(MODELS), views=VIEWS, size=SIZE, threads=0)
    a = e.estimate(s, 5).depth
    out = e.estimate(s, 5).write_depth_maps(tmp_path / "d")
    assert out.name == "5.pfm" and np.array_equal(read_pfm(out), a)


def test_backend_option(scene, estimates):
    onnx = ce.Engine(MODELS, views=VIEWS, size=SIZE, backend="onnx")
    assert onnx.backend == "onnx"
    # The graphs and the engine's kernels round differently, by float noise; how far it grows through the
    # cascade depends on the weights (photo_ft4: up to 7e-5 relative on 0.7 % of the pixels).
    np.testing.assert_allclose(onnx.estimate(scene, 6).depth, estimates[6].depth, rtol=1e-4, atol=1e-4)
    with pytest.raises(ce.InvalidOptionError, match="expected native, onnx or auto"):
        ce.Engine(MODELS, backend="cuda")


def test_device_warp_and_cpu_level_options(scene, estimates):
    # The device path (graph warping) on the CPU provider and the AVX2 kernels give the same
    # depth as the default engine, to float noise; the options read back.
    graph = ce.Engine(MODELS, views=VIEWS, size=SIZE, backend="onnx", device="cpu", warp="graph")
    assert (graph.options["device"], graph.options["warp"]) == ("cpu", "graph")
    np.testing.assert_allclose(graph.estimate(scene, 6).depth, estimates[6].depth, rtol=1e-4, atol=1e-4)
    avx2 = ce.Engine(MODELS, views=VIEWS, size=SIZE, backend="native", cpu_level="avx2")
    assert avx2.options["cpu_level"] == "avx2"
    np.testing.assert_array_equal(avx2.estimate(scene, 6).depth, estimates[6].depth)
    for bad in [dict(device="tpu"), dict(warp="device"), dict(cpu_level="sse9")]:
        with pytest.raises(ce.InvalidOptionError):
            ce.Engine(MODELS, **bad)


def test_masks_from_arrays_and_by_path(engine: ce.Engine, scene: ce.Scene, estimates, tmp_path):
    views = scene.views
    images = [scene.image(i) for i in range(len(scene))]
    h, w = images[0].shape[:2]
    keep = np.ones((h, w), dtype=bool)
    keep[:, : w // 2] = False  # the left half of view 0 gives no depth
    masked = _in_memory(scene, images, masks=[keep] + [None] * (len(views) - 1))
    assert np.array_equal(masked.mask(0), keep.astype(np.uint8)) and masked.mask(1) is None
    est = engine.estimate(masked, 0)
    dh, dw = est.depth.shape
    assert not np.any(est.depth[:, : dw // 2 - 1]), "depth in the masked half"
    # Outside the mask the depth is the unmasked one: the network saw the whole image.
    right = slice(dw // 2 + 1, None)
    assert np.array_equal(est.depth[:, right], estimates[0].depth[:, right])
    # A mask of the wrong size is a named error.
    with pytest.raises(ValueError, match=r"masks\[0\]: expected an"):
        _in_memory(scene, images, masks=[keep[1:]] + [None] * (len(views) - 1))
    # By path: masks/ beside images/ (COLMAP's NAME.png naming), or a folder given.
    copy = tmp_path / "scene"
    shutil.copytree(EXAMPLE, copy)
    first = Path(views[0].image_path).name
    (copy / "masks").mkdir()
    Image.fromarray(keep.astype(np.uint8) * 255).save(copy / "masks" / f"{first}.png")
    opened = ce.Scene.open(copy)
    assert np.array_equal(opened.mask(0), keep.astype(np.uint8)) and opened.mask(1) is None
    est2 = engine.estimate(opened, 0)
    assert np.array_equal(est2.depth, est.depth)
    elsewhere = ce.Scene.open(EXAMPLE, masks=copy / "masks")
    assert np.array_equal(elsewhere.mask(0), keep.astype(np.uint8))
    with pytest.raises(ValueError, match="--masks"):
        ce.Scene.open(EXAMPLE, masks=copy / "nonexistent")
