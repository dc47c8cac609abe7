"""Tests for cdsmvs.io: PFM, camera files, pair files, images, depth ranges."""

from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pytest

from cdsmvs.io import (
    Cam,
    base_depth_range,
    depth_hypotheses,
    load_image,
    read_cam,
    read_pair,
    read_pfm,
    resize_image,
    write_cam,
    write_pair,
    write_pfm,
)

SHARED = Path(__file__).resolve().parents[2].parent / "shared"


def _shared(rel: str) -> Path:
    p = SHARED / rel
    if not p.exists():
        if os.environ.get("CI") == "true":
            pytest.fail(f"missing shared data {p}")
        pytest.skip(f"shared data not available: {p}")
    return p


# ---------------------------------------------------------------------------------------------- PFM


def test_pfm_round_trip_grey_and_colour(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    grey = rng.random((5, 7), dtype=np.float32)
    colour = rng.random((4, 6, 3), dtype=np.float32)
    write_pfm(tmp_path / "g.pfm", grey)
    write_pfm(tmp_path / "c.pfm", colour)
    g = read_pfm(tmp_path / "g.pfm")
    c = read_pfm(tmp_path / "c.pfm")
    assert g.dtype == np.float32 and g.shape == (5, 7)
    assert c.dtype == np.float32 and c.shape == (4, 6, 3)
    np.testing.assert_array_equal(g, grey)
    np.testing.assert_array_equal(c, colour)
    # HxWx1 is written as a grey map; float64 input is stored as float32
    write_pfm(tmp_path / "g1.pfm", grey[..., None].astype(np.float64))
    np.testing.assert_array_equal(read_pfm(tmp_path / "g1.pfm"), grey)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["c.pfm", "g.pfm", "g1.pfm"]  # no temp files


def test_pfm_layout_bottom_to_top_little_endian(tmp_path: Path) -> None:
    arr = np.arange(6, dtype=np.float32).reshape(2, 3)
    write_pfm(tmp_path / "a.pfm", arr)
    raw = (tmp_path / "a.pfm").read_bytes()
    assert raw.startswith(b"Pf\n3 2\n-1\n")
    body = np.frombuffer(raw[len(b"Pf\n3 2\n-1\n") :], dtype="<f4").reshape(2, 3)
    np.testing.assert_array_equal(body, arr[::-1])


def test_pfm_big_endian_and_header_variants(tmp_path: Path) -> None:
    arr = np.array([[1.5, -2.0], [3.25, 4.0], [0.0, 7.0]], dtype=np.float32)
    body = np.flipud(arr).astype(">f4").tobytes()
    (tmp_path / "be.pfm").write_bytes(b"Pf\n2 3\n1.0\n" + body)
    np.testing.assert_array_equal(read_pfm(tmp_path / "be.pfm"), arr)
    # width and height on separate lines
    (tmp_path / "sp.pfm").write_bytes(b"Pf\n2\n3\n-1.000000\n" + np.flipud(arr).astype("<f4").tobytes())
    np.testing.assert_array_equal(read_pfm(tmp_path / "sp.pfm"), arr)
    # CRLF header lines
    (tmp_path / "crlf.pfm").write_bytes(b"Pf\r\n2 3\r\n-1\r\n" + np.flipud(arr).astype("<f4").tobytes())
    np.testing.assert_array_equal(read_pfm(tmp_path / "crlf.pfm"), arr)


def test_pfm_errors(tmp_path: Path) -> None:
    (tmp_path / "bad.pfm").write_bytes(b"P6\n2 2\n-1\n" + b"\0" * 16)
    with pytest.raises(ValueError, match="bad.pfm"):
        read_pfm(tmp_path / "bad.pfm")
    (tmp_path / "short.pfm").write_bytes(b"Pf\n2 2\n-1\n" + b"\0" * 15)
    with pytest.raises(ValueError, match="truncated"):
        read_pfm(tmp_path / "short.pfm")
    with pytest.raises(ValueError):
        write_pfm(tmp_path / "x.pfm", np.zeros((2, 2, 2), np.float32))


# ---------------------------------------------------------------------------------------------- cams


def _cam(**depth: float | int | None) -> Cam:
    rng = np.random.default_rng(1)
    e = np.eye(4)
    e[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    e[:3, 3] = rng.normal(size=3) * 100
    k = np.array([[2892.33057, -0.000229853045, 823.205505], [0, 2883.17554, 619.070923], [0, 0, 1]])
    return Cam(extrinsic=e, intrinsic=k, **depth)  # type: ignore[arg-type]


@pytest.mark.parametrize(
    "depth",
    [
        {},
        {"depth_min": 425.0, "depth_interval": 2.5},
        {"depth_min": 425.0, "depth_interval": 2.5, "num_depth": 192},
        {"depth_min": 1.7, "depth_interval": 0.0123, "num_depth": 128, "depth_max": 3.2744},
    ],
)
def test_cam_round_trip(tmp_path: Path, depth: dict[str, float]) -> None:
    cam = _cam(**depth)
    write_cam(tmp_path / "c.txt", cam)
    back = read_cam(tmp_path / "c.txt")
    np.testing.assert_array_equal(back.extrinsic, cam.extrinsic)
    np.testing.assert_array_equal(back.intrinsic, cam.intrinsic)
    assert back.extrinsic.dtype == np.float64 and back.intrinsic.shape == (3, 3)
    for f in ("depth_min", "depth_interval", "num_depth", "depth_max"):
        assert getattr(back, f) == getattr(cam, f)


def test_cam_blank_lines_and_field_counts(tmp_path: Path) -> None:
    text = (
        "\n\nextrinsic\n1 0 0 0\n\n0 1 0 0\n0 0 1 5\n0 0 0 1\n\n\n\nintrinsic\n100 0 50\n0 100 40\n0 0 1\n"
        "\n\n  2.0   0.01   192   3.92  \n\n"
    )
    (tmp_path / "c.txt").write_text(text)
    cam = read_cam(tmp_path / "c.txt")
    assert cam.extrinsic[2, 3] == 5.0
    assert cam.intrinsic[1, 2] == 40.0
    assert (cam.depth_min, cam.depth_interval, cam.num_depth, cam.depth_max) == (2.0, 0.01, 192, 3.92)
    (tmp_path / "c3.txt").write_text(text.replace("2.0   0.01   192   3.92", "2.0 0.01 96.0"))
    cam3 = read_cam(tmp_path / "c3.txt")
    assert cam3.num_depth == 96 and cam3.depth_max is None
    (tmp_path / "c0.txt").write_text(text.replace("2.0   0.01   192   3.92", ""))
    cam0 = read_cam(tmp_path / "c0.txt")
    assert cam0.depth_min is None and cam0.depth_interval is None


def test_cam_errors_name_file_and_line(tmp_path: Path) -> None:
    good = "extrinsic\n1 0 0 0\n0 1 0 0\n0 0 1 0\n0 0 0 1\n\nintrinsic\n1 0 0\n0 1 0\n0 0 1\n\n425 2.5\n"
    p = tmp_path / "cam_x.txt"
    p.write_text(good.replace("0 1 0 0\n", "0 one 0 0\n", 1))
    with pytest.raises(ValueError, match=r"cam_x\.txt:3:.*'one'"):
        read_cam(p)
    p.write_text(good.replace("425 2.5", "425 2.5 192 900 7"))
    with pytest.raises(ValueError, match=r"cam_x\.txt:12: depth line"):
        read_cam(p)
    p.write_text(good.replace("425 2.5", "425"))
    with pytest.raises(ValueError, match=r"cam_x\.txt:12"):
        read_cam(p)
    p.write_text(good.replace("intrinsic", "intrinsics"))
    with pytest.raises(ValueError, match=r"cam_x\.txt:7: expected 'intrinsic'"):
        read_cam(p)
    p.write_text("extrinsic\n1 0 0 0\n0 1 0 0\n")
    with pytest.raises(ValueError, match=r"cam_x\.txt.*extrinsic matrix"):
        read_cam(p)
    p.write_text(good.replace("425 2.5", "425 2.5 19.5"))
    with pytest.raises(ValueError, match="num_depth"):
        read_cam(p)


def test_base_depth_range_spec() -> None:
    two = _cam(depth_min=425.0, depth_interval=2.5)
    dmin, interval, dmax = base_depth_range(two, 192, 1.06)
    assert dmin == 425.0
    assert interval == pytest.approx(2.65)
    assert dmax == pytest.approx(931.1488, abs=1e-4)
    hyp = depth_hypotheses(dmin, interval, 192)
    assert hyp.dtype == np.float32 and hyp.shape == (192,)
    assert hyp[0] == 425.0 and float(hyp[-1]) == dmax
    # 3 fields with num_depth == numdepth: same interval
    three = _cam(depth_min=425.0, depth_interval=2.5, num_depth=192)
    assert base_depth_range(three, 192, 1.0)[1] == pytest.approx(2.5)
    # 3 fields, fewer file hypotheses than numdepth: same span, finer interval
    half = _cam(depth_min=425.0, depth_interval=5.0, num_depth=96)
    dmin, interval, dmax = base_depth_range(half, 192)
    assert interval == pytest.approx(2.5) and dmax == pytest.approx(425 + 191 * 2.5, abs=1e-3)
    # 4 fields: spec ignores the 4th field unless asked
    four = _cam(depth_min=2.0, depth_interval=0.01, num_depth=192, depth_max=5.0)
    assert base_depth_range(four, 192)[1] == pytest.approx(0.01)
    assert base_depth_range(four, 192, use_depth_max_field=True)[1] == pytest.approx(3.0 / 192)
    with pytest.raises(ValueError):
        base_depth_range(_cam(), 192)


def test_dtu_cam_and_golden_depth_values() -> None:
    cam = read_cam(_shared("data/dtu_scan24/cams/00000000_cam.txt"))
    fx = np.load(_shared("fixtures/official/dtu_scan24_ref0_320x256_v3.npz"))
    dmin, interval, dmax = base_depth_range(cam, 192, 1.06)
    np.testing.assert_array_equal(depth_hypotheses(dmin, interval, 192), fx["depth_values"])
    assert dmax == float(fx["depth_values"][-1])


# ---------------------------------------------------------------------------------------------- pairs


def test_pair_round_trip_and_variants(tmp_path: Path) -> None:
    pairs = [(0, [(1, 0.7733), (2, 1 / 3)]), (1, [(0, 12.5), (2, 0.0)]), (2, [])]
    write_pair(tmp_path / "pair.txt", pairs)
    assert read_pair(tmp_path / "pair.txt") == pairs
    # no scores, blank lines, the view among its own sources
    (tmp_path / "p2.txt").write_text("2\n\n5\n3 6 5 7\n\n6\n2 5 0.5 6 9.0\n\n")
    assert read_pair(tmp_path / "p2.txt") == [(5, [(6, 0.0), (7, 0.0)]), (6, [(5, 0.5)])]


def test_pair_errors(tmp_path: Path) -> None:
    p = tmp_path / "pair_bad.txt"
    p.write_text("2\n0\n2 1 0.5 2\n1\n1 0 0.5\n")
    with pytest.raises(ValueError, match=r"pair_bad\.txt:3"):
        read_pair(p)
    p.write_text("3\n0\n1 1 0.5\n1\n1 0 0.5\n")
    with pytest.raises(ValueError, match=r"pair_bad\.txt.*of 3 views"):
        read_pair(p)
    p.write_text("x\n")
    with pytest.raises(ValueError, match=r"pair_bad\.txt:1"):
        read_pair(p)


def test_dtu_pair_file() -> None:
    pairs = read_pair(_shared("data/dtu_scan24/pair.txt"))
    assert len(pairs) == 49
    assert pairs[0][0] == 0 and pairs[0][1][0] == (1, 0.7733)
    assert all(ref not in [s for s, _ in srcs] for ref, srcs in pairs)


# ---------------------------------------------------------------------------------------------- images


def test_load_image_colour_grey_rgba(tmp_path: Path) -> None:
    rgb = np.zeros((4, 5, 3), np.uint8)
    rgb[..., 0] = 255  # red
    rgb[1, 2] = (10, 20, 30)
    cv2.imwrite(str(tmp_path / "rgb.png"), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
    img = load_image(tmp_path / "rgb.png")
    assert img.dtype == np.float32 and img.shape == (4, 5, 3)
    np.testing.assert_array_equal(img, rgb.astype(np.float32) / np.float32(255))
    grey = np.arange(20, dtype=np.uint8).reshape(4, 5) * 10
    cv2.imwrite(str(tmp_path / "g.png"), grey)
    g = load_image(tmp_path / "g.png")
    assert g.shape == (4, 5, 3)
    np.testing.assert_array_equal(g[..., 1], grey / np.float32(255))
    rgba = np.concatenate([rgb, np.full((4, 5, 1), 7, np.uint8)], axis=2)
    cv2.imwrite(str(tmp_path / "a.png"), cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
    np.testing.assert_array_equal(load_image(tmp_path / "a.png"), img)
    with pytest.raises(FileNotFoundError):
        load_image(tmp_path / "missing.png")
    (tmp_path / "junk.png").write_bytes(b"not an image")
    with pytest.raises(ValueError, match="junk.png"):
        load_image(tmp_path / "junk.png")


def test_resize_image_is_opencv_bilinear() -> None:
    img = np.random.default_rng(2).random((12, 16, 3), dtype=np.float32)
    out = resize_image(img, 8, 6)
    assert out.shape == (6, 8, 3) and out.dtype == np.float32
    np.testing.assert_array_equal(out, cv2.resize(img, (8, 6), interpolation=cv2.INTER_LINEAR))
    np.testing.assert_array_equal(resize_image(img, 16, 12), img)


def test_golden_network_input_images() -> None:
    fx = np.load(_shared("fixtures/official/dtu_scan24_ref0_320x256_v3.npz"))
    for k, v in enumerate(fx["views"]):
        img = load_image(_shared(f"data/dtu_scan24/images/{int(v):08d}.jpg"))
        out = resize_image(img, 320, 256).transpose(2, 0, 1)
        np.testing.assert_array_equal(out, fx["images"][k])
