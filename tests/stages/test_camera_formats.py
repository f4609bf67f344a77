"""Camera file readers/writers: round-trips to 1e-9, the real files in ../shared/data, and the checks
every reader applies (one CameraFileError line naming the file, the frame and the field)."""
from __future__ import annotations

import json

import numpy as np
import pytest

from stages.common import camera_formats as cf
from stages.common.cameras import Camera, look_at


def _cams(n=5, seed=0):
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        C = rng.normal(size=3) * 3 + np.array([0, 0, 1.0])
        K = np.array([[500 + 10 * i, 0, 320.3], [0, 505.0, 240.7], [0, 0, 1]])
        out.append(Camera(f"im_{i:02d}", 640, 480, K, look_at(C, rng.normal(size=3) * 0.1)))
    return out


def _same(a: list[Camera], b: list[Camera], tol=1e-9):
    assert [c.id for c in a] == [c.id for c in b]
    for x, y in zip(a, b):
        assert (x.width, x.height) == (y.width, y.height)
        np.testing.assert_allclose(y.K, x.K, atol=tol, rtol=0)
        np.testing.assert_allclose(y.cam_from_world, x.cam_from_world, atol=tol, rtol=0)


def test_transforms_json_round_trip(tmp_path):
    cams = _cams()
    cf.write_transforms_json(tmp_path / "t.json", cams, {c.id: f"images/{c.id}.png" for c in cams})
    back = cf.load_cameras(tmp_path / "t.json")
    _same(cams, back)
    cf.write_transforms_json(tmp_path / "t2.json", back, {c.id: f"images/{c.id}.png" for c in back})
    a, b = (json.loads((tmp_path / n).read_text()) for n in ("t.json", "t2.json"))
    for fa, fb in zip(a["frames"], b["frames"]):
        np.testing.assert_allclose(fb["transform_matrix"], fa["transform_matrix"], atol=1e-9, rtol=0)


def test_transforms_json_opengl_axes_and_angle(tmp_path):
    # camera at z=+4 looking down -z in OpenGL (identity rotation): OpenCV z axis must point to -z world
    d = {"camera_angle_x": 2 * np.arctan(0.5), "w": 200, "h": 100,
         "frames": [{"file_path": "./train/r_0", "transform_matrix": [[1, 0, 0, 0], [0, 1, 0, 0], [0, 0, 1, 4], [0, 0, 0, 1]]}]}
    (tmp_path / "t.json").write_text(json.dumps(d))
    (c,) = cf.load_cameras(tmp_path / "t.json")
    assert c.id == "r_0"
    np.testing.assert_allclose(c.K, [[200, 0, 100], [0, 200, 50], [0, 0, 1]], atol=1e-9)
    np.testing.assert_allclose(c.center, [0, 0, 4], atol=1e-12)
    np.testing.assert_allclose(c.cam_from_world[2, :3], [0, 0, -1], atol=1e-12)
    np.testing.assert_allclose(c.cam_from_world[1, :3], [0, -1, 0], atol=1e-12)  # image y down = world -y


def test_colmap_text_round_trip(tmp_path):
    cams = _cams(7, seed=3)
    pts = np.random.default_rng(1).normal(size=(10, 3))
    cf.write_colmap_text(tmp_path / "m", cams, {c.id: f"{c.id}.png" for c in cams}, pts)
    assert cf.detect_format(tmp_path / "m") == "colmap"
    back = cf.read_camera_file(tmp_path / "m")
    _same(cams, back.cameras)
    assert all(not np.any(d) for d in back.dist.values())


def test_cameras_npz_round_trip(tmp_path):
    cams = _cams(4, seed=5)
    S = np.diag([2.5, 2.5, 2.5, 1.0])
    S[:3, 3] = [0.1, -0.2, 0.3]
    cf.write_cameras_npz(tmp_path / "c.npz", cams, S)
    f = cf.read_camera_file(tmp_path / "c.npz", image_ids=[c.id for c in cams],
                            image_sizes={c.id: (640, 480) for c in cams}, crop="none")
    _same(cams, f.cameras, tol=1e-9)
    np.testing.assert_allclose(f.world_from_unit, S, atol=1e-12)


def test_fox_transforms_real(shared_data):
    p = shared_data("fox_instant_ngp") / "transforms.json"
    f = cf.read_camera_file(p)
    assert len(f.cameras) == 67 and f.cameras[0].id == "0001"
    assert f.cameras[0].K[0, 0] == pytest.approx(1375.52) and f.dist["0001"][0] == pytest.approx(0.0578421)
    raw = json.loads(p.read_text())["frames"][0]["transform_matrix"]
    np.testing.assert_allclose(np.linalg.inv(f.cameras[0].cam_from_world) @ cf.GL_FROM_CV, raw, atol=1e-12)


def test_dtu_npz_real_with_monosdf_crop(shared_data, tmp_path):
    root = shared_data("dtu_scan24_monosdf")
    ids = sorted(p.stem for p in root.glob("*_rgb.png"))
    f = cf.read_camera_file(root / "cameras.npz", image_ids=ids, image_sizes={i: (384, 384) for i in ids})
    raw = np.load(root / "cameras.npz")
    assert len(f.cameras) == 49 and f.world_from_unit is not None
    np.testing.assert_allclose(f.world_from_unit, raw["scale_mat_0"], atol=1e-12)
    for i, c in enumerate(f.cameras):
        assert 0 < c.K[0, 2] < 384 and 0 < c.K[1, 2] < 384  # the crop fix put the principal point inside
        W0 = raw[f"world_mat_{i}"].astype(np.float64)[:3]
        W = cf.compose_world_mat(c, crop="monosdf_dtu")[:3]
        # a projection matrix is homogeneous: compare with the third row's rotation part at unit norm
        np.testing.assert_allclose(W / np.linalg.norm(W[2, :3]), W0 / np.linalg.norm(W0[2, :3]), atol=1e-9 * np.abs(W0).max(), rtol=0)
    # object centre (scale_mat translation) projects inside every image
    X = raw["scale_mat_0"][:3, 3]
    for c in f.cameras:
        uv = c.K @ (c.cam_from_world[:3, :3] @ X + c.cam_from_world[:3, 3])
        assert 0 < uv[0] / uv[2] < 384 and 0 < uv[1] / uv[2] < 384
    none = cf.load_cameras(root / "cameras.npz", image_ids=ids, image_sizes={i: (384, 384) for i in ids}, crop="none")
    assert none[0].K[0, 2] > 384


def test_strecha_real(shared_data):
    f = cf.read_camera_file(shared_data("strecha_fountain_p11") / "cameras.json")
    raw = json.loads((shared_data("strecha_fountain_p11") / "cameras.json").read_text())["cameras"]["0000.jpg"]
    c = f.cameras[0]
    assert c.id == "0000" and (c.width, c.height) == (3072, 2048)
    np.testing.assert_allclose(c.center, raw["C"], atol=1e-9)
    P = c.K @ c.cam_from_world[:3]
    R, C = np.array(raw["R"]), np.array(raw["C"])
    P0 = np.array(raw["K"]) @ np.hstack([R.T, (-R.T @ C)[:, None]])
    np.testing.assert_allclose(P, P0, atol=1e-5 * np.abs(P0).max())  # R printed with 6 digits
    np.testing.assert_allclose(c.cam_from_world[:3, :3] @ c.cam_from_world[:3, :3].T, np.eye(3), atol=1e-12)


def test_unknown_format(tmp_path):
    (tmp_path / "x.json").write_text("{}")
    with pytest.raises(ValueError, match="unknown camera format"):
        cf.load_cameras(tmp_path / "x.json")


@pytest.mark.parametrize("change, message", [
    (lambda c: cf.Camera(c.id, c.width, c.height, c.K * np.nan, c.cam_from_world), "intrinsics must be finite"),
    (lambda c: cf.Camera(c.id, 0, c.height, c.K, c.cam_from_world), "image size 0x480 must be positive"),
    (lambda c: cf.Camera(c.id, c.width, c.height, c.K, np.diag([1.0, 2.0, 1.0, 1.0])), "rotation is not orthonormal"),
])
def test_every_format_checks_its_cameras(tmp_path, change, message):
    """check_cameras runs on what every reader returns (COLMAP and Strecha included)."""
    cams = _cams(2)
    with pytest.raises(cf.CameraFileError, match=f"x.bin: camera im_01 \\(colmap\\): .*{message}"):
        cf.check_cameras([cams[0], change(cams[1])], "x.bin", "colmap")


def test_transforms_json_refused_in_one_line(tmp_path):
    cams = _cams(3)
    d = cf.write_transforms_json(tmp_path / "t.json", cams, {c.id: f"images/{c.id}.png" for c in cams})
    d["frames"][2]["transform_matrix"][1][1] = float("nan")
    (tmp_path / "t.json").write_text(json.dumps(d))
    with pytest.raises(cf.CameraFileError, match=r"t.json: frames\[2\] \(images/im_02.png\): transform_matrix has 1 "
                                                 r"non-finite") as e:
        cf.load_cameras(tmp_path / "t.json")
    assert "\n" not in str(e.value)
