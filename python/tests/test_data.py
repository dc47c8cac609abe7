"""Tests for cdsmvs.data: the three training-layout loaders on tiny folders built here."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

from cdsmvs.data import (
    BlendedMVSDataset,
    DTUTrainDataset,
    MVSNetTrainDataset,
    resize_depth_nearest,
)
from cdsmvs.io import (
    Cam,
    base_depth_range,
    depth_hypotheses,
    load_image,
    read_cam,
    read_pair,
    read_pfm,
    write_cam,
    write_pair,
    write_pfm,
)
from cdsmvs.synth import generate

W, H = 128, 96


@pytest.fixture(scope="module")
def synth_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    root = tmp_path_factory.mktemp("synth")
    generate(root, 2, seed=21, size=(W, H), views=4, workers=1, ext="png")
    return root


def _world_points(k: np.ndarray, e: np.ndarray, depth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """World points of all pixels with depth > 0 (and their mask)."""
    vv, uu = np.mgrid[0 : depth.shape[0], 0 : depth.shape[1]].astype(np.float64)
    z = depth.astype(np.float64)
    pc = np.linalg.inv(k) @ np.stack([(uu * z).ravel(), (vv * z).ravel(), z.ravel()])
    xw = np.linalg.inv(e) @ np.vstack([pc, np.ones((1, pc.shape[1]))])
    return xw[:3].T.reshape(depth.shape + (3,)), depth > 0


def _check_sample(s: dict[str, object], v: int, h: int, w: int, numdepth: int = 192) -> None:
    imgs = s["imgs"]
    assert isinstance(imgs, torch.Tensor) and imgs.shape == (v, 3, h, w) and imgs.dtype == torch.float32
    assert s["intrinsics"].shape == (v, 3, 3)  # type: ignore[union-attr]
    assert s["extrinsics"].shape == (v, 4, 4)  # type: ignore[union-attr]
    dv = s["depth_values"]
    assert isinstance(dv, torch.Tensor) and dv.shape == (numdepth,) and dv.dtype == torch.float32
    assert float(dv[0]) == pytest.approx(s["depth_min"], rel=1e-6) and float(dv[-1]) == s["depth_max"]
    assert isinstance(s["depth_interval"], float)
    gt, mask = s["depth_gt"], s["mask"]
    assert isinstance(gt, torch.Tensor) and gt.shape == (h, w) and gt.dtype == torch.float32
    assert isinstance(mask, torch.Tensor) and mask.dtype == torch.bool
    assert torch.equal(mask, gt > 0)
    assert 0.0 <= float(imgs.min()) and float(imgs.max()) <= 1.0


# ---------------------------------------------------------------------------------------------- synthetic


def test_mvsnet_train_dataset_basic(synth_root: Path) -> None:
    ds = MVSNetTrainDataset(synth_root, num_views=3)
    assert len(ds) == 2 * 4 and ds.scenes == ["scene_0000", "scene_0001"]
    s = ds[1]
    _check_sample(s, 3, H, W)
    scene = synth_root / "scene_0000"
    ref, srcs = read_pair(scene / "pair.txt")[1]
    views = [ref] + [i for i, _ in srcs[:2]]
    assert s["view_ids"].tolist() == views  # type: ignore[union-attr]
    assert s["scene"] == "scene_0000"
    for i, v in enumerate(views):
        cam = read_cam(scene / "cams" / f"{v:08d}_cam.txt")
        np.testing.assert_allclose(s["intrinsics"][i].numpy(), cam.intrinsic, rtol=1e-6)  # type: ignore[index]
        np.testing.assert_allclose(s["extrinsics"][i].numpy(), cam.extrinsic, rtol=1e-6, atol=1e-6)  # type: ignore[index]
        img = load_image(scene / "images" / f"{v:08d}.png")
        np.testing.assert_array_equal(s["imgs"][i].numpy(), img.transpose(2, 0, 1))  # type: ignore[index]
    np.testing.assert_array_equal(s["depth_gt"].numpy(), read_pfm(scene / "depths" / f"{ref:08d}.pfm"))  # type: ignore[union-attr]
    dmin, interval, dmax = base_depth_range(read_cam(scene / "cams" / f"{ref:08d}_cam.txt"))
    np.testing.assert_array_equal(s["depth_values"].numpy(), depth_hypotheses(dmin, interval))  # type: ignore[union-attr]
    assert s["depth_interval"] == interval and s["depth_max"] == dmax
    # scene list (names or file), views beyond the pair list are skipped
    assert len(MVSNetTrainDataset(synth_root, scenes=["scene_0001"])) == 4
    (synth_root / "list.txt").write_text("# training\nscene_0001\n\n")
    assert len(MVSNetTrainDataset(synth_root, scenes=synth_root / "list.txt")) == 4
    too_many = MVSNetTrainDataset(synth_root, num_views=5)
    assert len(too_many) == 0 and too_many.skipped == 8
    s4 = MVSNetTrainDataset(synth_root, num_views=4, interval_scale=1.5, numdepth=64)[0]
    _check_sample(s4, 4, H, W, numdepth=64)


def test_resize_and_crop_keep_geometry(synth_root: Path) -> None:
    full = MVSNetTrainDataset(synth_root, num_views=2)[0]
    half = MVSNetTrainDataset(synth_root, num_views=2, size=(W // 2, H // 2))[0]
    _check_sample(half, 2, H // 2, W // 2)
    k_full = full["intrinsics"][0].double().numpy()  # type: ignore[index]
    e = full["extrinsics"][0].double().numpy()  # type: ignore[index]
    k_half = half["intrinsics"][0].double().numpy()  # type: ignore[index]
    np.testing.assert_allclose(k_half[:2], k_full[:2] / 2, rtol=1e-6)
    # Halved depth + halved K back-project to the same world points as every second full-res pixel.
    x_full, m_full = _world_points(k_full, e, full["depth_gt"].numpy())  # type: ignore[union-attr]
    x_half, m_half = _world_points(k_half, e, half["depth_gt"].numpy())  # type: ignore[union-attr]
    np.testing.assert_array_equal(m_half, m_full[::2, ::2])
    np.testing.assert_allclose(x_half[m_half], x_full[::2, ::2][m_half], atol=1e-4)

    crop = MVSNetTrainDataset(synth_root, num_views=2, crop=(64, 48))[0]
    _check_sample(crop, 2, 48, 64)
    x0, y0 = (W - 64) // 2, (H - 48) // 2
    k_crop = crop["intrinsics"][0].double().numpy()  # type: ignore[index]
    np.testing.assert_allclose(k_crop[:2, 2], k_full[:2, 2] - [x0, y0], rtol=1e-6)
    np.testing.assert_array_equal(
        crop["imgs"].numpy(), full["imgs"][:, :, y0 : y0 + 48, x0 : x0 + 64].numpy()
    )  # type: ignore[index, union-attr]
    x_crop, m_crop = _world_points(k_crop, e, crop["depth_gt"].numpy())  # type: ignore[union-attr]
    np.testing.assert_allclose(x_crop[m_crop], x_full[y0 : y0 + 48, x0 : x0 + 64][m_crop], atol=1e-4)
    with pytest.raises(ValueError, match="crop"):
        MVSNetTrainDataset(synth_root, crop=(W + 1, H))[0]


def test_random_crop_reproducible(synth_root: Path) -> None:
    def offsets(ds: MVSNetTrainDataset) -> list[tuple[float, float]]:
        return [tuple(ds[i]["intrinsics"][0, :2, 2].tolist()) for i in range(len(ds))]  # type: ignore[index, misc]

    a = MVSNetTrainDataset(synth_root, crop=(64, 64), random_crop=True, seed=3)
    b = MVSNetTrainDataset(synth_root, crop=(64, 64), random_crop=True, seed=3)
    assert offsets(a) == offsets(b)
    first = offsets(a)
    a.set_epoch(1)
    assert offsets(a) != first
    s = a[0]
    _check_sample(s, 3, 64, 64)
    # all views share the crop window
    k = s["intrinsics"]
    assert torch.allclose(k[0, :2, 2], k[1, :2, 2]) and torch.allclose(k[0, :2, 2], k[2, :2, 2])  # type: ignore[index]
    # random sources: reproducible, drawn from the best `source_pool` listed sources
    rs = MVSNetTrainDataset(synth_root, num_views=3, random_sources=True, source_pool=2, seed=1)
    rs2 = MVSNetTrainDataset(synth_root, num_views=3, random_sources=True, source_pool=2, seed=1)
    pairs = dict(read_pair(synth_root / "scene_0000" / "pair.txt"))
    for i in range(4):
        ids = rs[i]["view_ids"].tolist()  # type: ignore[union-attr]
        assert ids == rs2[i]["view_ids"].tolist()  # type: ignore[union-attr]
        assert sorted(ids[1:]) == sorted(v for v, _ in pairs[ids[0]][:2])
    seen = set()
    wide = MVSNetTrainDataset(synth_root, num_views=2, random_sources=True, source_pool=3)
    for epoch in range(12):
        wide.set_epoch(epoch)
        seen.add(int(wide[0]["view_ids"][1]))  # type: ignore[index]
    assert seen == {v for v, _ in pairs[0][:3]}


def test_dataloader_collates(synth_root: Path) -> None:
    ds = MVSNetTrainDataset(synth_root, num_views=3, size=(64, 48))
    batch = next(iter(DataLoader(ds, batch_size=2, shuffle=False)))
    assert batch["imgs"].shape == (2, 3, 3, 48, 64)
    assert batch["depth_values"].shape == (2, 192)
    assert batch["depth_interval"].shape == (2,)
    assert batch["mask"].dtype == torch.bool
    assert batch["scene"] == ["scene_0000", "scene_0000"]


def test_resize_depth_nearest_convention() -> None:
    d = np.arange(12, dtype=np.float32).reshape(3, 4)
    up = resize_depth_nearest(d, 8, 6)
    np.testing.assert_array_equal(up[::2, ::2], d)  # target pixel 2j takes source pixel j
    np.testing.assert_array_equal(resize_depth_nearest(up, 4, 3), d)


# ---------------------------------------------------------------------------------------------- DTU


def _make_dtu(root: Path, synth_scene: Path, raw: bool) -> None:
    n = len(read_pair(synth_scene / "pair.txt"))
    (root / "Cameras" / "train").mkdir(parents=True)
    rect = root / "Rectified" / "scan7_train"
    rect.mkdir(parents=True)
    depth_dir = root / ("Depths_raw/scan7" if raw else "Depths/scan7_train")
    depth_dir.mkdir(parents=True)
    shutil.copy(synth_scene / "pair.txt", root / "Cameras" / "pair.txt")
    for v in range(n):
        cam = read_cam(synth_scene / "cams" / f"{v:08d}_cam.txt")
        k = cam.intrinsic.copy()
        k[:2] /= 4  # MVSNet's training cams are for the quarter-size depth maps
        write_cam(
            root / "Cameras" / "train" / f"{v:08d}_cam.txt",
            Cam(cam.extrinsic, k, depth_min=cam.depth_min, depth_interval=cam.depth_interval),
        )
        img = cv2.imread(str(synth_scene / "images" / f"{v:08d}.png"))
        for light in range(3):
            cv2.imwrite(
                str(rect / f"rect_{v + 1:03d}_{light}_r5000.png"),
                (img * (1.0 - 0.2 * light)).astype(np.uint8),
            )
        depth = read_pfm(synth_scene / "depths" / f"{v:08d}.pfm")
        if raw:
            padded = np.pad(depth, ((8, 8), (16, 16)))
            write_pfm(depth_dir / f"depth_map_{v:04d}.pfm", np.repeat(np.repeat(padded, 2, 0), 2, 1))
        else:
            write_pfm(depth_dir / f"depth_map_{v:04d}.pfm", depth[::4, ::4])


def test_dtu_train_dataset(tmp_path: Path, synth_root: Path) -> None:
    scene = synth_root / "scene_0000"
    _make_dtu(tmp_path, scene, raw=False)
    ds = DTUTrainDataset(tmp_path, num_views=3, lights=[0, 2])
    assert len(ds) == 2 * 4 and ds.scans == ["scan7"]
    ref_syn = MVSNetTrainDataset(synth_root, num_views=3, scenes=["scene_0000"])
    s0, s2 = ds[0], ds[4]  # same reference view, lights 0 and 2
    _check_sample(s0, 3, H, W)
    assert s0["view_ids"].tolist() == s2["view_ids"].tolist() == ref_syn[0]["view_ids"].tolist()  # type: ignore[union-attr]
    assert float(s2["imgs"].mean()) < float(s0["imgs"].mean())  # type: ignore[union-attr]
    # K restored to the image size (x4), interval scaled by 1.06 by default
    torch.testing.assert_close(s0["intrinsics"], ref_syn[0]["intrinsics"])
    cam = read_cam(scene / "cams" / "00000000_cam.txt")
    assert s0["depth_interval"] == pytest.approx(cam.depth_interval * 1.06)  # type: ignore[operator]
    # quarter-size depth brought to the image size by nearest neighbour
    gt = s0["depth_gt"].numpy()  # type: ignore[union-attr]
    full = read_pfm(scene / "depths" / "00000000.pfm")
    assert gt.shape == full.shape
    np.testing.assert_array_equal(gt[::4, ::4], full[::4, ::4])
    assert len(DTUTrainDataset(tmp_path, scans=[7], lights=[3])) == 4
    assert len(DTUTrainDataset(tmp_path, scans=["scan7_train"])) == 7 * 4
    explicit = DTUTrainDataset(tmp_path, intrinsic_scale=4.0, lights=[0])[0]
    torch.testing.assert_close(explicit["intrinsics"], s0["intrinsics"])


def test_dtu_raw_depth(tmp_path: Path, synth_root: Path) -> None:
    scene = synth_root / "scene_0001"
    _make_dtu(tmp_path, scene, raw=True)
    ds = DTUTrainDataset(tmp_path, num_views=2, lights=[1], crop=(96, 64))
    s = ds[2]
    _check_sample(s, 2, 64, 96)
    ref = int(s["view_ids"][0])  # type: ignore[index]
    full = read_pfm(scene / "depths" / f"{ref:08d}.pfm")
    x0, y0 = (W - 96) // 2, (H - 64) // 2
    np.testing.assert_array_equal(s["depth_gt"].numpy(), full[y0 : y0 + 64, x0 : x0 + 96])  # type: ignore[union-attr]


# ---------------------------------------------------------------------------------------------- BlendedMVS


def test_blendedmvs_dataset(tmp_path: Path, synth_root: Path) -> None:
    for name in ("scene_0000", "scene_0001"):
        src = synth_root / name
        pid = tmp_path / f"5a{name[-4:]}bc"
        for sub in ("blended_images", "cams", "rendered_depth_maps"):
            (pid / sub).mkdir(parents=True)
        pairs = read_pair(src / "pair.txt")
        write_pair(pid / "cams" / "pair.txt", pairs)
        for v in range(len(pairs)):
            img = cv2.imread(str(src / "images" / f"{v:08d}.png"))
            cv2.imwrite(str(pid / "blended_images" / f"{v:08d}.jpg"), img, [cv2.IMWRITE_JPEG_QUALITY, 100])
            cv2.imwrite(str(pid / "blended_images" / f"{v:08d}_masked.jpg"), img * 0)
            shutil.copy(src / "cams" / f"{v:08d}_cam.txt", pid / "cams" / f"{v:08d}_cam.txt")
            shutil.copy(src / "depths" / f"{v:08d}.pfm", pid / "rendered_depth_maps" / f"{v:08d}.pfm")
    ds = BlendedMVSDataset(tmp_path, num_views=3)
    assert len(ds) == 8 and ds.scenes == ["5a0000bc", "5a0001bc"]
    ref = MVSNetTrainDataset(synth_root, num_views=3)
    for i in (0, 5):
        a, b = ds[i], ref[i]
        _check_sample(a, 3, H, W)
        for key in ("intrinsics", "extrinsics", "depth_values", "depth_gt", "mask", "view_ids"):
            torch.testing.assert_close(a[key], b[key])
        assert float((a["imgs"] - b["imgs"]).abs().mean()) < 0.05  # JPEG (4:2:0) vs PNG  # type: ignore[operator]
    (tmp_path / "training_list.txt").write_text("5a0001bc\n")
    assert len(BlendedMVSDataset(tmp_path, scenes=tmp_path / "training_list.txt")) == 4
