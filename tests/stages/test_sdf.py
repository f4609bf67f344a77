"""sdf stage: exact-answer unit tests (init, splat, NeuS weights, homography) and a tiny end-to-end fit
with resume-after-kill determinism, on an analytic textured sphere rendered here (no ingest needed)."""
from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import pytest
import torch

from runner.context import StageContext
from stages.common.cameras import Camera, look_at, write_camera_set
from stages.common.io import read_index, write_exr, write_image_set, write_json, write_mask

from stages.sdf import Params, fit_sdf, run
from stages.sdf.losses import plane_homography
from stages.sdf.model import ExportedSDF, SDFNetwork
from stages.sdf.planes import project_wavelet, sample_planes
from stages.sdf.rays import near_far_sphere
from stages.sdf.render import OccupancyGrid, coarse_samples, render_rays
from stages.sdf.train import level_weights

WORLD_FROM_UNIT = np.array([[2.0, 0, 0, 1.0], [0, 2.0, 0, -0.5], [0, 0, 2.0, 0.25], [0, 0, 0, 1]])


def make_sphere_scene(root: Path, views: int = 8, res: int = 32, radius_unit: float = 0.45) -> dict:
    """A textured sphere (unit frame radius ``radius_unit`` at the origin) seen by ``views`` cameras:
    image_set, camera_set (world = 2 * unit + c), depth_set (exact), mask_set, wavelet_features."""
    s, c = 2.0, WORLD_FROM_UNIT[:3, 3]
    K = np.array([[res * 1.2, 0, res / 2], [0, res * 1.2, res / 2], [0, 0, 1.0]])
    cams, ims, deps, masks, ids = [], [], [], [], []
    for i in range(views):
        az = 2 * math.pi * i / views
        el = 0.3 * math.sin(3 * az)
        centre_u = 2.4 * np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])
        M_u = look_at(centre_u, np.zeros(3))
        # world pose: X_w = s X_u + c  ->  cam_from_world = [R, t_u*s - R c] / keeps rigid R
        M_w = np.eye(4); M_w[:3, :3] = M_u[:3, :3]; M_w[:3, 3] = s * M_u[:3, 3] - M_u[:3, :3] @ c
        u, v = np.meshgrid(np.arange(res) + 0.5, np.arange(res) + 0.5)
        dc = np.stack([(u - K[0, 2]) / K[0, 0], (v - K[1, 2]) / K[1, 1], np.ones_like(u)], -1)
        dcn = dc / np.linalg.norm(dc, axis=-1, keepdims=True)
        R = M_u[:3, :3]
        d = dcn @ R
        o = -R.T @ M_u[:3, 3]
        b = d @ o
        disc = b * b - (o @ o - radius_unit ** 2)
        hit = disc > 0
        tt = -b - np.sqrt(np.maximum(disc, 0))
        p = o + d * tt[..., None]
        tex = 0.5 + 0.4 * np.sin(7 * p[..., 0]) * np.cos(5 * p[..., 1] + 3 * p[..., 2])
        col = np.stack([tex, 0.6 * tex + 0.2, 0.9 - 0.6 * tex], -1)
        img = np.where(hit[..., None], col, 0.05)
        ims.append((np.clip(img, 0, 1) * 255).astype(np.uint8))
        deps.append(np.where(hit, tt * dcn[..., 2], 0).astype(np.float32))
        masks.append(hit)
        ids.append(f"v{i:02d}")
        cams.append(Camera(ids[-1], res, res, K, M_w))
    d_img, d_cam, d_dep, d_msk, d_wav = (root / n for n in ("images", "cameras", "depth", "masks", "wavelet"))
    write_image_set(d_img, ids, ims)
    write_camera_set(d_cam, cams, WORLD_FROM_UNIT)
    d_dep.mkdir(parents=True, exist_ok=True); d_msk.mkdir(parents=True, exist_ok=True)
    d_wav.mkdir(parents=True, exist_ok=True)
    de, me, we = [], [], []
    rng = np.random.default_rng(0)
    for i, z, m in zip(ids, deps, masks):
        write_exr(d_dep / f"{i}.exr", z); write_exr(d_dep / f"{i}_conf.exr", (z > 0).astype(np.float32))
        de.append({"id": i, "depth": f"{i}.exr", "confidence": f"{i}_conf.exr", "width": res, "height": res})
        write_mask(d_msk / f"{i}.png", m)
        me.append({"id": i, "file": f"{i}.png", "width": res, "height": res})
        np.save(d_wav / f"{i}.npy", rng.normal(size=(4, res // 4, res // 4)).astype(np.float32))
        we.append({"id": i, "file": f"{i}.npy", "shape": [4, res // 4, res // 4]})
    write_json(d_dep / "index.json", {"schema": "depth_set", "frame": "unit", "units": "unit sphere", "depths": de})
    write_json(d_msk / "index.json", {"schema": "mask_set", "foreground_value": 255, "masks": me})
    write_json(d_wav / "index.json", {"schema": "wavelet_features", "features": we, "selected": ids, "channels": 4})
    return {"images": d_img, "cameras": d_cam, "depth": d_dep, "masks": d_msk, "wavelet": d_wav,
            "radius_unit": radius_unit}


# -- exact-answer units -----------------------------------------------------------------------------
def test_geometric_init_is_sphere():
    torch.manual_seed(0)
    net = SDFNetwork(Params(init_radius=0.5, fine_levels=(32, 64)), 4, torch.randn(3, 4, 64, 64))
    x = torch.randn(2000, 3)
    x = x / x.norm(dim=-1, keepdim=True) * torch.rand(2000, 1) * 0.95
    with torch.no_grad():
        f = net.sdf_only(net.fused_planes(), x)
    err = (f - (x.norm(dim=-1) - 0.5)).abs()
    assert float(err.max()) < 1e-2, float(err.max())
    near = (x.norm(dim=-1) - 0.5).abs() < 0.1
    assert float(err[near].mean()) < 1e-3


def test_no_triplane_and_no_unet_variants_start_identical():
    x = torch.rand(100, 3) * 2 - 1
    outs = []
    for kw in ({}, {"no_unet": True}, {"no_wavelet": True}, {"no_triplane": True}):
        torch.manual_seed(0)
        net = SDFNetwork(Params(fine_levels=(32,), **kw), 4, torch.randn(3, 4, 64, 64))
        with torch.no_grad():
            outs.append(net.sdf_only(net.fused_planes(), x))
    assert all(torch.allclose(outs[0], o, atol=2e-3) for o in outs[1:])
    assert (outs[0] - (x.norm(dim=-1) - 0.5)).abs().max() < 1e-2


def test_projection_splat_lands_on_cells_with_cos_weights():
    R = 8
    cell = lambda i: -1 + (2 * i + 1) / R                 # centre of cell i
    pts = torch.tensor([[cell(2), cell(5), cell(1)], [cell(2), cell(5), cell(6)]], dtype=torch.float32)
    dirs = torch.nn.functional.normalize(torch.tensor([[0.0, 0.6, 0.8], [0.8, 0.0, 0.6]]), dim=-1)
    feats = torch.tensor([[1.0], [3.0]])
    z = project_wavelet(pts, feats, dirs, R)
    # xy plane (normal z): both land on (row y=5, col x=2): weights |d_z| = 0.8, 0.6
    assert math.isclose(float(z[0, 0, 5, 2]), (0.8 * 1 + 0.6 * 3) / 1.4, rel_tol=1e-6)
    # xz plane (normal y): point 0 weight 0.6 at (row z=1, col x=2); point 1 weight 0 -> cell empty
    assert math.isclose(float(z[1, 0, 1, 2]), 1.0, rel_tol=1e-6)
    assert float(z[1, 0, 6, 2]) == 0.0
    # yz plane (normal x): point 1 (weight 0.8) at (row z=6, col y=5); point 0 weight 0
    assert math.isclose(float(z[2, 0, 6, 5]), 3.0, rel_tol=1e-6)
    assert int((z != 0).sum()) == 3
    # the lookup reads the same cells back
    back = sample_planes(z, pts)
    assert math.isclose(float(back[0, 0]), float(z[0, 0, 5, 2]), rel_tol=1e-6)


class _Plane(torch.nn.Module):
    """SDF of the plane x = 0.2 (inside for x > 0.2 : f = 0.2 - x ... sign: outside where x < 0.2)."""

    def __init__(self, inv_s: float):
        super().__init__()
        self.v = torch.nn.Parameter(torch.tensor(math.log(inv_s) / 10))
        self.bg_color = torch.nn.Parameter(torch.zeros(3))
        self.background = None     # the constant colour beyond the sphere

    def inv_s(self):
        return torch.exp(self.v * 10)

    def sdf_only(self, fused, x):
        return 0.2 - x[:, 0]

    def sdf_and_feature(self, fused, x):
        return torch.stack([0.2 - x[:, 0], torch.zeros_like(x[:, 0])], -1)

    def radiance(self, x, d, n, f):
        return torch.full_like(x, 0.5)


def test_neus_weights_of_plane_peak_at_true_depth():
    net = _Plane(400.0)
    o = torch.tensor([[-2.0, 0.0, 0.0], [-2.0, 0.1, -0.1]])
    d = torch.nn.functional.normalize(torch.tensor([[1.0, 0.0, 0.0], [1.0, 0.1, 0.05]]), dim=-1)
    cfg = Params(n_coarse=64, n_importance=64, n_extra=0)
    r = render_rays(net, None, o, d, cfg, None, 1.0, deterministic=True, need_graph=False)
    true_t = (0.2 - o[:, 0]) / d[:, 0]
    peak = r.t[torch.arange(2), r.weights.argmax(-1)]
    assert torch.allclose(peak, true_t, atol=0.01), (peak, true_t)
    assert torch.allclose(r.depth_t, true_t, atol=0.01)
    assert (r.opacity > 0.98).all()
    near, far, hit = near_far_sphere(o, d, 1.0)
    assert hit.all() and abs(float(near[0]) - 1.0) < 1e-6 and abs(float(far[0]) - 3.0) < 1e-6


def test_homography_maps_plane_point_between_cameras():
    K = torch.tensor([[100.0, 0, 64], [0, 100.0, 48], [0, 0, 1]])
    c_r = torch.tensor(look_at(np.array([0.2, -2.5, 0.4]), np.zeros(3)), dtype=torch.float32)
    c_s = torch.tensor(look_at(np.array([1.8, -1.6, 0.9]), np.array([0.1, 0, 0])), dtype=torch.float32)
    q = torch.tensor([[0.1, -0.2, 0.05]])
    n = torch.nn.functional.normalize(torch.tensor([[0.3, -1.0, 0.2]]), dim=-1)
    H = plane_homography(K, K, c_r, c_s, q, n)[0]
    # another point on the same plane
    t1 = torch.nn.functional.normalize(torch.linalg.cross(n[0], torch.tensor([0.0, 0, 1])), dim=0)
    X = q[0] + 0.3 * t1 + 0.2 * torch.linalg.cross(n[0], t1)
    proj = lambda cam: (K @ (cam[:3, :3] @ X + cam[:3, 3]))
    pr, ps = proj(c_r), proj(c_s)
    m = H @ (pr / pr[2])
    assert torch.allclose(m[:2] / m[2], ps[:2] / ps[2], atol=1e-3), (m[:2] / m[2], ps[:2] / ps[2])


# -- end to end ---------------------------------------------------------------------------------------
QUICK = dict(iterations=12, rays=64, n_coarse=16, n_importance=8, n_extra=4, eik_points=32, plane_res=16,
             unet_base=8, hidden=32, color_hidden=32, feature_dim=8, holdout_every=4, heldout_scale=0.5,
             checkpoint_every=4, threads=1, fine_levels=(32,), warm_steps=6, warm_points=512, tsdf_voxels=32, bg_plane_res=32)


def test_sdf_stage_runs_and_resume_matches_uninterrupted(tmp_path):
    sc = make_sphere_scene(tmp_path / "scene", views=8, res=24)
    p = Params(**QUICK)
    ins = {k: sc[k] for k in ("images", "cameras", "depth", "wavelet", "masks")}
    # uninterrupted, through run(ctx, params)
    ctx = StageContext.for_test(tmp_path / "a", inputs={**ins, "inpainted": None}, outputs=["model", "figures"])
    run(ctx, p)
    idx_a = read_index(ctx.output("model"))
    assert idx_a["schema"] == "sdf_model" and idx_a["heldout"]["ids"] == ["v02", "v06"]
    assert set(idx_a["heldout"]["psnr"]) == {"v02", "v06"} and idx_a["budget"]["render_steps"] == p.iterations
    timed = json.loads((ctx.stage_dir / "timings.json").read_text())       # how fast: beside, not inside
    assert timed["samples_per_s_fwd_bwd"] > 0 and timed["stage_s"] > 0 and "tsdf_s" in timed

    def keys(o):
        return [k for k, v in o.items() for k in [k, *keys(v)]] if isinstance(o, dict) else \
            [k for v in o for k in keys(v)] if isinstance(o, list) else []
    clock = [k for k in keys({k: v for k, v in idx_a.items() if k != "config"})    # (config: the params)
             if (k in timed and k != "note") or k.endswith("seconds")]
    assert not clock, clock
    from runner.files import folder_digest                # so a refit publishes the same bytes, and what
    ctx2 = StageContext.for_test(tmp_path / "a2", inputs={**ins, "inpainted": None}, outputs=["model", "figures"])
    run(ctx2, p)                                          # reads it (the mesh) stays cached
    for out in ("model", "figures"):
        assert folder_digest(ctx.output(out))[0] == folder_digest(ctx2.output(out))[0], out
    assert (ctx.output("model") / "sdf.pt").exists()
    from data_schemas.payload import check_artifact
    check_artifact(ctx.output("model"), "sdf_model", "sdf.model")
    check_artifact(ctx.output("figures"), "figures", "sdf.figures")
    figs = read_index(ctx.output("figures"))["figures"]
    assert {f["file"] for f in figs} == {"loss_curves.png", "heldout_views.png"}
    # "killed" after 6 steps (checkpoint at 4), then resumed in a fresh call
    ck = tmp_path / "b_ck"; ck.mkdir()
    args = dict(images=sc["images"], cameras=sc["cameras"], depth=sc["depth"], wavelet=sc["wavelet"],
                masks=sc["masks"], inpainted=None, params=p, checkpoint_dir=ck, log=lambda s: None)
    fit_sdf(out_model=tmp_path / "b1", out_figures=tmp_path / "b1f", stop_after=6, **args)
    st = torch.load(ck / "sdf_train.pt", weights_only=False)
    assert st["step"] == 4
    fit_sdf(out_model=tmp_path / "b2", out_figures=tmp_path / "b2f", **args)
    a = torch.load(ctx.output("model") / "model.pt", weights_only=False)["state_dict"]
    b = torch.load(tmp_path / "b2" / "model.pt", weights_only=False)["state_dict"]
    for k in a:
        assert torch.allclose(a[k], b[k], atol=1e-6, rtol=1e-5), k
    exported = torch.jit.load(str(tmp_path / "b2" / "sdf.pt"))
    x = torch.zeros(1, 3)
    with torch.no_grad():
        assert float(exported(x)) < 0  # the origin is inside


def _fit_steps(sc: dict, p: Params, stop_after: int | None = None):
    """The sdf stage's fit without its export (no TorchScript, figures or held-out renders) -> TrainState."""
    from stages.sdf import prepare_fit
    from stages.sdf.train import train
    s = prepare_fit(sc["images"], sc["cameras"], sc["depth"], sc["wavelet"], sc["masks"], None, p, log=lambda m: None)
    return train(s.net, s.data, s.params, s.vol, None, s.digest, log=lambda m: None, stop_after=stop_after)


def test_color_warmup_holds_the_warm_start_surface_and_s_while_the_colours_learn(tmp_path):
    sc = make_sphere_scene(tmp_path / "scene", views=6, res=16)
    p = Params(**{**QUICK, "color_warmup": 3})
    w, c, r = (_fit_steps(sc, p, p.warm_steps + k).model for k in (0, 3, 4))
    colour = [k for k in w if k.startswith(("color.", "bg_color"))]
    geometry = [k for k in w if k not in colour and k != "variance" and w[k].is_floating_point()]
    assert colour and geometry and "planes" in geometry
    assert all(torch.equal(w[k], c[k]) for k in geometry)                # the surface is held ...
    assert float(c["variance"]) == pytest.approx(math.log(max(p.warm_inv_s, p.s_floor)) / 10.0)   # ... and s at its start
    assert any(not torch.equal(w[k], c[k]) for k in colour)              # while the colours learn
    assert any(not torch.equal(c[k], r[k]) for k in geometry)            # then the geometry moves again

def test_render_geometry_lr_and_ramp_scale_the_geometry_steps_and_leave_the_colours_alone(tmp_path):
    """After the warm start, one rendering step with the geometry's lr scaled by 0.5 and ramped over 4
    steps (1/8 of the lr): the same draws and gradients as without, so Adam moves every geometry
    tensor by exactly 1/8 of its unscaled step and every colour tensor by the same step."""
    sc = make_sphere_scene(tmp_path / "scene", views=6, res=16)
    base = Params(**QUICK)
    scaled = Params(**{**QUICK, "render_geometry_lr": 0.5, "render_geometry_ramp": 4})
    w, a = (_fit_steps(sc, base, base.warm_steps + k).model for k in (0, 1))
    b = _fit_steps(sc, scaled, base.warm_steps + 1).model
    colour = [k for k in w if k.startswith(("color.", "bg_color"))]
    geometry = [k for k in w if k not in colour and w[k].is_floating_point() and not torch.equal(w[k], a[k])]
    assert "planes" in geometry and "variance" in geometry and any(not torch.equal(w[k], a[k]) for k in colour)
    w["variance"] = torch.tensor(math.log(max(base.warm_inv_s, base.s_floor)) / 10.0)   # s is reset when rendering starts
    for k in geometry:
        assert torch.allclose(b[k] - w[k], (a[k] - w[k]) / 8, atol=1e-6, rtol=1e-3), k
    for k in colour:
        assert torch.allclose(b[k] - w[k], a[k] - w[k], atol=1e-7), k


def test_s_floor_holds_s_at_or_above_it_through_the_rendering_phase(tmp_path):
    sc = make_sphere_scene(tmp_path / "scene", views=6, res=16)
    s_end = {}
    for floor in (0.0, 400.0):
        p = Params(**{**QUICK, "s_floor": floor, "warm_inv_s": 300.0, "lr_mlp": 0.05})
        s_end[floor] = [c["s"] for c in _fit_steps(sc, p).curve if c["phase"] == "render"]
    assert min(s_end[400.0]) >= 400.0 - 1e-3 and min(s_end[0.0]) < 400.0, s_end
    # with the background model s_floor_nerf is the floor in its place
    for nerf_floor in (0.0, 400.0):
        p = Params(**{**QUICK, "background": "nerf", "s_floor": 400.0, "s_floor_nerf": nerf_floor,
                      "warm_inv_s": 300.0, "lr_mlp": 0.05, "color_refine": "off"})
        assert p.floor_s == nerf_floor and Params(**{**QUICK, "s_floor_nerf": nerf_floor}).floor_s == 400.0
        s_nerf = [c["s"] for c in _fit_steps(sc, p).curve if c["phase"] == "render"]
        assert (min(s_nerf) >= 400.0 - 1e-3) == (nerf_floor == 400.0), (nerf_floor, s_nerf)
    cold = Params(**{**QUICK, "s_floor": 400.0, "warm_start": False})    # from scratch: no floor
    assert max(c["s"] for c in _fit_steps(sc, cold).curve) < 100.0

def test_laplacian_is_two_over_r_on_a_sphere_and_the_ripple_s_on_a_rippled_plane():
    from stages.sdf.losses import curvature, laplacian
    rng = torch.Generator().manual_seed(0)
    u = torch.nn.functional.normalize(torch.randn(200, 3, generator=rng, dtype=torch.float64), dim=-1)
    for r, tol in ((0.5, 1e-4), (0.05, 1e-2)):  # a body and a thin part: 2 / r, to O((h / r)^2)
        lap = laplacian(lambda q: q.norm(dim=-1) - r, r * u, 2.0 / 512)
        assert lap.numpy() == pytest.approx(2.0 / r, rel=tol)
    a, k = 0.003, 2 * math.pi / 0.02              # a 0.3 % ripple of 2 % wavelength on a plane
    x = torch.rand(200, 3, generator=rng, dtype=torch.float64) - 0.5
    lap = laplacian(lambda q: q[:, 2] - a * torch.sin(k * q[:, 0]), x, 1e-4)
    assert lap.double().numpy() == pytest.approx((a * k * k * torch.sin(k * x[:, 0])).numpy(), rel=1e-3, abs=1e-3)
    assert float(curvature(lap)) == pytest.approx(float((a * k * k * torch.sin(k * x[:, 0])).abs().mean()), rel=1e-3)
    assert float(curvature(laplacian(lambda q: q @ torch.tensor([0.6, 0.0, 0.8], dtype=q.dtype) - 0.1, x, 0.004))) < 1e-9


def test_w_curvature_adds_the_term_in_both_phases(tmp_path):
    from stages.sdf.train import curvature_h
    sc = make_sphere_scene(tmp_path / "scene", views=6, res=16)
    on = _fit_steps(sc, Params(**{**QUICK, "w_curvature": 1e-3})).curve      # logged at steps 1, 11 and 18
    off = _fit_steps(sc, Params(**QUICK)).curve
    assert {c["phase"] for c in on if c.get("curvature", 0) > 0} == {"warm", "render"}, on
    assert not any("curvature" in c for c in off)
    assert curvature_h(Params(**QUICK)) == pytest.approx(2.0 / 32) and curvature_h(Params()) == pytest.approx(2.0 / 512)


def test_w_tsdf_hinge_holds_the_fusions_sign_off_the_band_in_the_rendering_phase(tmp_path):
    from stages.sdf import prepare_fit
    from stages.sdf.train import tsdf_hinge
    sc = make_sphere_scene(tmp_path / "scene", views=6, res=16)
    p = Params(**{**QUICK, "w_tsdf_hinge": 1.0, "warm_points": 4096})
    curve = _fit_steps(sc, p).curve
    assert [c["phase"] for c in curve if "tsdf_hinge" in c] == ["render", "render"], curve
    s = prepare_fit(sc["images"], sc["cameras"], sc["depth"], sc["wavelet"], sc["masks"], None, p, log=lambda m: None)
    gen = lambda: torch.Generator().manual_seed(0)

    class Exact(torch.nn.Module):              # the sphere the fusion saw, radius 0.45 (unit frame)
        def sdf_only(self, fused, x, r=0.45):
            return x.norm(dim=-1) - r
    cpu = torch.device("cpu")
    assert float(tsdf_hinge(Exact(), None, s.vol, p, gen(), cpu, False)) < 0.01 * s.vol.trunc
    flipped = float(tsdf_hinge(type("F", (), {"sdf_only": lambda self, f, x: 0.45 - x.norm(dim=-1)})(), None, s.vol, p,
                               gen(), cpu, False))
    assert flipped > 0.5 * s.vol.trunc


def test_bf16_falls_back_to_fp32_with_a_log_line_where_the_device_has_none(tmp_path, monkeypatch):
    import importlib
    T = importlib.import_module("stages.sdf.train")   # the package re-exports the function train
    assert isinstance(T.fast_bf16(torch.device("cpu")), bool)
    sc = make_sphere_scene(tmp_path / "scene", views=6, res=16)
    seen = []
    monkeypatch.setattr(T, "fast_bf16", lambda dev: False)
    args = dict(images=sc["images"], cameras=sc["cameras"], depth=sc["depth"], wavelet=sc["wavelet"],
                masks=sc["masks"], inpainted=None, checkpoint_dir=None, log=seen.append)
    fit_sdf(out_model=tmp_path / "m", out_figures=tmp_path / "f", params=Params(**{**QUICK, "bf16": True}),
            stop_after=2, **args)
    assert any("no native bfloat16" in s for s in seen)
    seen.clear()
    fit_sdf(out_model=tmp_path / "m2", out_figures=tmp_path / "f2", params=Params(**{**QUICK, "bf16": False}),
            stop_after=2, **args)
    assert not any("bfloat16" in s for s in seen)


def _one_step_terms(data, p, net, vol=None):
    """Loss terms of the first rendering step of ``net`` under ``p`` (same draws for every p)."""
    from stages.sdf.losses import PatchViews
    from stages.sdf.render import OccupancyGrid
    from stages.sdf.train import neus_step
    gen = torch.Generator().manual_seed(0)
    views = PatchViews.build(data) if p.w_patch > 0 else None
    terms, _, _ = neus_step(net, data, p, gen, torch.device("cpu"), 1.0, OccupancyGrid(16), False, views)
    return {k: float(v.detach()) for k, v in terms.items()}


def test_each_ablation_switch_changes_the_model_or_the_loss(tmp_path):
    """Table 3 switches on one code path: each one removes what it names, and nothing else."""
    from stages.sdf import build_wavelet_planes, read_wavelet_features
    from stages.sdf.rays import build_pools, load_inputs
    sc = make_sphere_scene(tmp_path / "scene", views=4, res=16)
    data, _ = load_inputs(sc["images"], sc["cameras"], sc["depth"], sc["masks"], None, 0)
    build_pools(data, 1.0)
    base = Params(**{**QUICK, "plane_res": 16})

    def net_for(p):
        torch.manual_seed(0)
        feats, _, note = read_wavelet_features(sc["wavelet"], p.single_scale_wavelet)
        z = build_wavelet_planes(data, feats, p.plane_res, 1) if p.use_wavelet else None
        return SDFNetwork(p, 4, z), note

    full, _ = net_for(base)
    assert full.planes is not None and full.unet is not None and full.wavelet_channels == 4
    assert float(full.wavelet_planes.abs().sum()) > 0 and full.fine.levels == (32,)
    nt, _ = net_for(Params(**{**QUICK, "no_triplane": True}))
    assert nt.planes is None and nt.unet is None and nt.fine.levels == () and nt.wavelet_channels == 0
    nw, _ = net_for(Params(**{**QUICK, "no_wavelet": True}))
    assert nw.planes is not None and nw.wavelet_channels == 0 and nw.fine.levels == (32,)
    nu, _ = net_for(Params(**{**QUICK, "no_unet": True}))
    assert nu.unet is None and nu.wavelet_channels == 4
    _, note = net_for(Params(**{**QUICK, "single_scale_wavelet": True}))
    assert "single_scale_wavelet requested" in note     # these features carry no per-scale maps: said so
    t_full = _one_step_terms(data, base, net_for(base)[0])
    assert {"color", "mask", "eikonal", "depth"} <= set(t_full)
    t_ce = _one_step_terms(data, Params(**{**QUICK, "no_ce": True}), net_for(base)[0])
    assert t_ce["color"] != pytest.approx(t_full["color"], rel=1e-3)     # L1 instead of BCE
    assert t_ce["depth"] == pytest.approx(t_full["depth"], rel=1e-6)     # same batch, same draws
    assert "depth" not in _one_step_terms(data, Params(**{**QUICK, "no_depth": True}), net_for(base)[0])
    assert "eikonal" not in _one_step_terms(data, Params(**{**QUICK, "no_eikonal": True}), net_for(base)[0])
    assert "patch" in t_full and "patch" not in _one_step_terms(data, Params(**{**QUICK, "w_patch": 0.0}), net_for(base)[0])


def test_depth_conf_min_takes_the_hole_fill_out_of_the_depth_loss(tmp_path):
    """Half the depth pixels get the hole fill's confidence (0.2) and a wrong depth: with depth_conf_min
    0.5 the depth term is what it is with their depth right; without, it sees the error."""
    from stages.sdf import build_wavelet_planes, read_wavelet_features
    from stages.sdf.rays import build_pools, load_inputs
    sc = make_sphere_scene(tmp_path / "scene", views=4, res=16)
    data, _ = load_inputs(sc["images"], sc["cameras"], sc["depth"], sc["masks"], None, 0)
    build_pools(data, 1.0)
    feats, _, _ = read_wavelet_features(sc["wavelet"], False)

    def term(conf_min, depth):
        p = Params(**{**QUICK, "plane_res": 16, "w_patch": 0.0, "depth_conf_min": conf_min})
        torch.manual_seed(0)
        net = SDFNetwork(p, 4, build_wavelet_planes(data, feats, p.plane_res, 1))
        data.depth = depth
        return _one_step_terms(data, p, net)["depth"]

    right = data.depth.clone()
    filled = torch.arange(right.numel()) % 2 == 0
    data.conf = torch.where(filled, 0.2, 1.0)
    wrong = torch.where(filled, right * 1.5, right)
    assert term(0.5, wrong) == pytest.approx(term(0.5, right), rel=1e-6)
    assert term(0.0, wrong) > 2 * term(0.0, right)


def test_depth_robust_rel_keeps_the_square_for_inliers_and_fades_an_outliers_pull():
    """The Cauchy form of the depth loss: at 0 it is the square of Eq. 12; with scale 1 % of the prior's depth
    an inlier (0.1 %) pulls as the square does and an outlier (30 %) pulls at least 100x less."""
    from stages.sdf import losses as L
    prior = torch.full((4,), 3.0)
    pred = (prior * torch.tensor([1.001, 0.999, 1.0005, 1.3])).requires_grad_(True)
    conf = torch.tensor([1.0, 0.5, 1.0, 0.2])
    plain = L.depth_mse(pred, prior, conf)
    with torch.no_grad():
        assert float(plain) == pytest.approx(float((conf * (pred - prior) ** 2).sum() / conf.sum()), rel=1e-6)
        assert float(L.depth_mse(pred, prior, conf, 0.0)) == float(plain)
    g_sq = torch.autograd.grad(plain, pred)[0]
    g_rb = torch.autograd.grad(L.depth_mse(pred, prior, conf, 0.01), pred)[0]
    assert torch.allclose(g_rb[:3], g_sq[:3], rtol=0.02)
    assert abs(float(g_rb[3])) < abs(float(g_sq[3])) / 100


def test_depth_robust_rel_reaches_the_rendering_step(tmp_path):
    """Half the depth pixels 50 % too deep: the Cauchy depth term sees far less of that error than the square."""
    from stages.sdf import build_wavelet_planes, read_wavelet_features
    from stages.sdf.rays import build_pools, load_inputs
    sc = make_sphere_scene(tmp_path / "scene", views=4, res=16)
    data, _ = load_inputs(sc["images"], sc["cameras"], sc["depth"], sc["masks"], None, 0)
    build_pools(data, 1.0)
    feats, _, _ = read_wavelet_features(sc["wavelet"], False)
    data.depth = torch.where(torch.arange(data.depth.numel()) % 2 == 0, data.depth * 1.5, data.depth)

    def term(robust):
        p = Params(**{**QUICK, "plane_res": 16, "w_patch": 0.0, "depth_robust_rel": robust})
        torch.manual_seed(0)
        return _one_step_terms(data, p, SDFNetwork(p, 4, build_wavelet_planes(data, feats, p.plane_res, 1)))["depth"]

    assert term(0.01) < term(0.0) / 5


def test_s_from_color_holds_s_in_the_mask_and_depth_terms_and_leaves_their_values(tmp_path):
    """With ``s_from: color`` the mask and depth terms keep their values and still reach the SDF, but not s;
    the colour term still moves s. With ``all`` the mask term moves s too."""
    from stages.sdf import build_wavelet_planes, read_wavelet_features
    from stages.sdf.losses import PatchViews
    from stages.sdf.rays import build_pools, load_inputs
    from stages.sdf.render import OccupancyGrid
    from stages.sdf.train import neus_step
    sc = make_sphere_scene(tmp_path / "scene", views=4, res=16)
    data, _ = load_inputs(sc["images"], sc["cameras"], sc["depth"], sc["masks"], None, 0)
    build_pools(data, 1.0)
    feats, _, _ = read_wavelet_features(sc["wavelet"], False)

    def grads(s_from):
        p = Params(**{**QUICK, "plane_res": 16, "w_patch": 0.0, "s_from": s_from, "init_radius": 0.3})
        torch.manual_seed(0)
        net = SDFNetwork(p, 4, build_wavelet_planes(data, feats, p.plane_res, 1))
        terms, _, _ = neus_step(net, data, p, torch.Generator().manual_seed(0), torch.device("cpu"), 1.0,
                                OccupancyGrid(16), False, None)
        out = {}
        for k in ("color", "mask", "depth"):
            g_s, g_mlp = torch.autograd.grad(terms[k], [net.variance, net.sdf.last.weight], retain_graph=True,
                                             allow_unused=True)
            out[k] = (float(terms[k]), 0.0 if g_s is None else abs(float(g_s)), float(g_mlp.abs().sum()))
        return out

    full, held = grads("all"), grads("color")
    for k in ("mask", "depth"):
        assert held[k][0] == pytest.approx(full[k][0], rel=1e-6)           # the same loss value
        assert held[k][1] == 0.0 and full[k][1] > 0                         # s: held / moved
        assert held[k][2] == pytest.approx(full[k][2], rel=1e-5) and held[k][2] > 0   # the SDF: the same pull
    assert held["color"][1] == pytest.approx(full["color"][1], rel=1e-6) and held["color"][1] > 0


def _ablations(tmp_path, switches):
    sc = make_sphere_scene(tmp_path / "scene", views=4, res=16)
    for sw in switches:
        p = Params(**{**QUICK, "iterations": 2, "holdout_every": 0, "w_patch": 0.0, sw: 0.1 if sw == "w_patch" else True})
        idx = fit_sdf(images=sc["images"], cameras=sc["cameras"], depth=sc["depth"], wavelet=sc["wavelet"],
                      masks=sc["masks"], inpainted=None, out_model=tmp_path / sw, out_figures=tmp_path / f"{sw}_f",
                      params=p, log=lambda s: None)
        assert math.isfinite(idx["final"]["loss"]) and idx["final"]["step"] == p.iterations + (
            0 if p.no_depth else p.warm_steps)
        assert ("patch" in idx["final"]) == (sw == "w_patch")


def test_structural_switches_run(tmp_path):
    """The switches that change the network or add a loss path (fast)."""
    _ablations(tmp_path, ("no_triplane", "no_unet", "w_patch"))


@pytest.mark.slow
def test_all_ablation_switches_run(tmp_path):
    _ablations(tmp_path, ("no_triplane", "no_wavelet", "no_unet", "no_ce", "no_depth", "no_eikonal",
                          "single_scale_wavelet", "w_patch"))


@pytest.mark.slow
def test_resume_after_sigkill_matches_uninterrupted(tmp_path):
    """A real SIGKILL of a training subprocess after its first checkpoint, then a resumed run."""
    import os, signal, subprocess, sys, time
    sc = make_sphere_scene(tmp_path / "scene", views=6, res=20)
    kw = {**QUICK, "iterations": 40, "checkpoint_every": 5}
    code = (f"import sys; sys.path.insert(0, {str(Path(__file__).resolve().parents[2])!r})\n"
            "from pathlib import Path\nfrom stages.sdf import Params, fit_sdf\n"
            f"fit_sdf(images=Path({str(sc['images'])!r}), cameras=Path({str(sc['cameras'])!r}), "
            f"depth=Path({str(sc['depth'])!r}), wavelet=Path({str(sc['wavelet'])!r}), masks=Path({str(sc['masks'])!r}), "
            f"inpainted=None, out_model=Path(sys.argv[1]), out_figures=Path(sys.argv[1]) / 'f', "
            f"params=Params(**{kw!r}), checkpoint_dir=Path(sys.argv[2]), log=lambda s: None)\n")
    ck = tmp_path / "ck"; ck.mkdir()
    p = subprocess.Popen([sys.executable, "-c", code, str(tmp_path / "killed"), str(ck)])
    t0 = time.time()
    while not (ck / "sdf_train.pt").exists() and time.time() - t0 < 300:
        time.sleep(0.05)
    os.kill(p.pid, signal.SIGKILL); p.wait()
    step = torch.load(ck / "sdf_train.pt", weights_only=False)["step"]
    assert 0 < step < 40
    subprocess.run([sys.executable, "-c", code, str(tmp_path / "resumed"), str(ck)], check=True)
    ck2 = tmp_path / "ck2"; ck2.mkdir()
    subprocess.run([sys.executable, "-c", code, str(tmp_path / "straight"), str(ck2)], check=True)
    a = torch.load(tmp_path / "resumed" / "model.pt", weights_only=False)["state_dict"]
    b = torch.load(tmp_path / "straight" / "model.pt", weights_only=False)["state_dict"]
    for k in a:
        assert torch.allclose(a[k], b[k], atol=1e-6, rtol=1e-5), k


def test_distractor_pixels_are_neither_foreground_nor_background(tmp_path):
    """masks-stage distractor PNGs (255 = distractor) become ignore pixels: no colour, no mask loss."""
    from stages.sdf.rays import build_pools, load_inputs
    sc = make_sphere_scene(tmp_path, views=3, res=16)
    idx = read_index(sc["masks"])
    ents = []
    for e in idx["masks"]:
        d = np.zeros((16, 16), bool)
        d[:4, :] = True                      # a distractor band across the top (background there)
        write_mask(sc["masks"] / f"{e['id']}_d.png", d)
        ents.append({"id": e["id"], "file": f"{e['id']}_d.png", "width": 16, "height": 16})
    idx["distractors"] = ents
    write_json(sc["masks"] / "index.json", idx)
    data, _ = load_inputs(sc["images"], sc["cameras"], sc["depth"], sc["masks"], None, 0)
    top = (data.uv[:, 1] < 4)
    assert torch.all(data.mask[top & (data.mask != 1)] == -1)
    build_pools(data, 1.0)
    assert not top[data.bg_pool].any() and not (data.mask[data.fg_pool] < 1).any()


# -- representation, warm start, sampling -------------------------------------------------------------
def test_plane_lookup_gradients_are_exact_to_second_order():
    torch.manual_seed(0)
    planes = torch.randn(3, 5, 8, 8, dtype=torch.float64)
    x = (torch.rand(300, 3, dtype=torch.float64) * 1.6 - 0.8).requires_grad_(True)
    a = sample_planes(planes, x)
    g = torch.autograd.grad(a.sum(), x, create_graph=True)[0]
    eps = 1e-6
    for k in range(3):
        e = torch.zeros(3, dtype=torch.float64); e[k] = eps
        fd = (sample_planes(planes, x + e).sum(-1) - sample_planes(planes, x - e).sum(-1)) / (2 * eps)
        assert torch.allclose(g[:, k], fd, atol=1e-5)
    p2 = planes.clone().requires_grad_(True)                  # the Eikonal path reaches the planes
    g2 = torch.autograd.grad(sample_planes(p2, x).sum(), x, create_graph=True)[0]
    (g2 ** 2).sum().backward()
    assert p2.grad is not None and float(p2.grad.abs().sum()) > 0


def test_fine_levels_read_each_level_like_grid_sample():
    from stages.sdf.planes import FineLevels
    torch.manual_seed(0)
    fl = FineLevels((4, 8, 16), 3)
    with torch.no_grad():
        for pl in fl.planes:
            pl.normal_()
    x = torch.rand(200, 3) * 2.2 - 1.1
    w = torch.tensor([1.0, 0.5, 0.25])
    got = torch.cat(fl.parts(x, w), -1).reshape(200, 3, 3, 3)              # [N, L, plane, C]
    for i, pl in enumerate(fl.level_planes()):
        want = sample_planes(pl, x).reshape(200, 3, 3) * w[i]
        assert torch.allclose(got[:, i], want, atol=1e-5), i
    assert torch.cat(fl.parts(torch.zeros(0, 3), w), -1).shape == (0, 27)   # an empty batch (no_eikonal's warm step)


def test_export_equals_network_with_fine_levels(tmp_path):
    torch.manual_seed(0)
    p = Params(fine_levels=(16, 32), plane_res=16, unet_base=4)
    net = SDFNetwork(p, 4, torch.randn(3, 4, 16, 16))
    with torch.no_grad():
        for pl in net.fine.planes:
            pl.normal_(0, 0.3)
        net.planes.normal_(0, 0.3)
        net.sdf.last.weight.normal_(0, 0.1)
        net.level_weights.copy_(torch.tensor([1.0, 0.5]))
    x = torch.rand(500, 3) * 2 - 1
    ex = torch.jit.script(ExportedSDF(net))
    ex.save(str(tmp_path / "sdf.pt"))
    with torch.no_grad():
        a = net.sdf_only(net.fused_planes(), x)
        b = torch.jit.load(str(tmp_path / "sdf.pt"))(x)
    assert float((a - (x.norm(dim=-1) - 0.5)).abs().mean()) > 1e-3      # the planes really matter
    assert torch.allclose(a, b, atol=1e-5)


def test_level_weights_open_coarse_to_fine():
    assert level_weights(0, 100, 3).tolist() == [0.0, 0.0, 0.0]
    assert torch.allclose(level_weights(50, 100, 3), torch.tensor([1.0, 0.5, 0.0]))
    assert level_weights(100, 100, 3).tolist() == [1.0, 1.0, 1.0]
    assert level_weights(7, 0, 2).tolist() == [1.0, 1.0]


class _Ball(torch.nn.Module):
    def __init__(self, r):
        super().__init__()
        self.r = r

    def forward(self, x):
        return x.norm(dim=-1) - self.r


def test_occupancy_grid_puts_coarse_samples_in_the_surface_band():
    ball = _Ball(0.5)
    occ = OccupancyGrid(64)
    share = occ.refresh(ball, band=0.02)
    assert 0.0 < share < 0.1
    o = torch.tensor([[0.0, -2.0, 0.0], [0.1, -2.0, 0.2]])
    d = torch.nn.functional.normalize(torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, -0.05]]), dim=-1)
    near, far, _ = near_far_sphere(o, d, 1.0)
    t = coarse_samples(o, d, near, far, 32, occ, torch.Generator().manual_seed(0), False)
    hit = -(o * d).sum(-1) - torch.sqrt((o * d).sum(-1) ** 2 - (o * o).sum(-1) + 0.25)   # first hit of the ball
    far_hit = 2 * (-(o * d).sum(-1)) - hit
    dist = torch.minimum((t - hit[:, None]).abs(), (t - far_hit[:, None]).abs())
    assert float((dist < 0.06).float().mean()) > 0.9                   # stratified would give ~0.08
    plain = coarse_samples(o, d, near, far, 32, None, torch.Generator().manual_seed(0), False)
    assert float((torch.minimum((plain - hit[:, None]).abs(), (plain - far_hit[:, None]).abs()) < 0.06).float().mean()) < 0.2


def test_tsdf_warm_start_targets_on_an_exact_sphere(tmp_path):
    from stages.sdf.rays import load_inputs
    from stages.sdf.warmstart import fuse_tsdf, sample_volume, warm_targets
    sc = make_sphere_scene(tmp_path, views=8, res=48)
    data, _ = load_inputs(sc["images"], sc["cameras"], sc["depth"], sc["masks"], None, 0)
    vol = fuse_tsdf(data, Params(tsdf_voxels=64))
    r = sc["radius_unit"]
    assert vol.views == 8 and vol.band.shape[0] > 1000
    # the fused zero crossing along radial lines lies on the sphere (band values are projective
    # distances, so only the crossing is exact)
    dirs = torch.nn.functional.normalize(torch.randn(200, 3, generator=torch.Generator().manual_seed(0)), dim=-1)
    rad = torch.linspace(0.6 * r, 1.4 * r, 400)
    vals = sample_volume(vol, (dirs[:, None] * rad[None, :, None]).reshape(-1, 3)).reshape(200, -1)
    first = (vals > 0).float().argmax(-1)
    assert bool((first > 0).all())
    v0, v1 = vals.gather(1, (first - 1)[:, None])[:, 0], vals.gather(1, first[:, None])[:, 0]
    cross = rad[first - 1] + (rad[1] - rad[0]) * v0 / (v0 - v1)
    assert float((cross - r).abs().median()) < 0.15 * vol.voxel, float((cross - r).abs().median())
    assert float((cross - r).abs().max()) < 1.0 * vol.voxel
    # warm-start targets: points near the fused surface, saturating at the truncation
    x, t, fused = warm_targets(vol, 2000, torch.Generator().manual_seed(0), band_share=1.0)
    assert float(((x.norm(dim=-1) - r).abs() < 1.5 * vol.trunc).float().mean()) > 0.99
    assert float(t.abs().max()) <= vol.trunc + 1e-6 and float(fused.float().mean()) > 0.9
    # carved outside (background rays), solid deep inside (never observed)
    vals = sample_volume(vol, torch.tensor([[0.0, 0.0, 0.0], [0.0, 0.0, 0.9], [0.75, 0.0, 0.0]]))
    assert float(vals[0]) == -1.0 and float(vals[1]) == 1.0 and float(vals[2]) == 1.0


def _slab_rays(half: float = 0.03, res: int = 48, views: int = 12):
    """A thin slab |x| <= half, |y|, |z| <= 0.5 (unit frame) seen by ``views`` cameras: RayData with exact
    z-depth and masks."""
    K = torch.tensor([[res * 1.2, 0, res / 2], [0, res * 1.2, res / 2], [0, 0, 1.0]])
    lo, hi = np.array([-half, -0.5, -0.5]), np.array([half, 0.5, 0.5])
    cams, depth, mask = [], [], []
    u, v = np.meshgrid(np.arange(res) + 0.5, np.arange(res) + 0.5)
    dc = np.stack([(u - res / 2) / (res * 1.2), (v - res / 2) / (res * 1.2), np.ones_like(u)], -1).reshape(-1, 3)
    dcn = dc / np.linalg.norm(dc, axis=-1, keepdims=True)
    for i in range(views):
        az, el = 2 * math.pi * (i + 0.25) / views, 0.35 * math.sin(2 * math.pi * i / views * 3)
        c = 2.4 * np.array([math.cos(az) * math.cos(el), math.sin(az) * math.cos(el), math.sin(el)])
        M = look_at(c, np.zeros(3))
        d = dcn @ M[:3, :3]
        o = -M[:3, :3].T @ M[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (lo - o) / d, (hi - o) / d
        tn, tf = np.minimum(t1, t2).max(-1), np.maximum(t1, t2).min(-1)
        hit = (tf >= tn) & (tf > 0)
        depth.append(np.where(hit, tn * dcn[:, 2], 0.0))
        mask.append(hit.astype(np.float32))
        cams.append(M)
    P = res * res
    from stages.sdf.rays import RayData
    return RayData(ids=[f"v{i}" for i in range(views)], sizes=[(res, res)] * views,
                   offsets=[i * P for i in range(views + 1)], K=K.expand(views, 3, 3).clone(),
                   cam=torch.tensor(np.stack(cams), dtype=torch.float32),
                   view=torch.arange(views).repeat_interleave(P), uv=torch.zeros(views * P, 2),
                   rgb=torch.zeros(views * P, 3), mask=torch.tensor(np.concatenate(mask)),
                   depth=torch.tensor(np.concatenate(depth), dtype=torch.float32),
                   conf=torch.ones(views * P), train_views=list(range(views)), heldout_views=[])



def test_tsdf_behind_band_keeps_a_thin_slab_thin():
    """A slab 2 voxels thick, exact depth from 12 views around it: the symmetric 4-voxel band fuses the
    near side's "inside" over the far side's free space and fattens it by more than a voxel; a view
    that speaks only 2 voxels behind its depth keeps it within half a voxel of its thickness."""
    from stages.sdf.warmstart import fuse_tsdf, hinge_depth, sample_volume, warm_targets
    data, xs = _slab_rays(), torch.linspace(-0.3, 0.3, 601)
    extent = {}
    for behind in (0.0, 2.0):
        vol = fuse_tsdf(data, Params(tsdf_voxels=64, tsdf_behind_voxels=behind))
        pts = torch.stack([xs, torch.full_like(xs, 0.2), torch.full_like(xs, 0.1)], -1)
        inside = xs[sample_volume(vol, pts) < 0]
        extent[behind] = float(inside.max() - inside.min())
    assert extent[0.0] > 0.06 + vol.voxel and abs(extent[2.0] - 0.06) < 0.5 * vol.voxel, extent
    # deep voxels every view sees past the behind band are only known to be inside: a hinge at that depth
    x, t, fused = warm_targets(vol, 4000, torch.Generator().manual_seed(0))
    h = hinge_depth(vol, x)
    assert h is not None and float(h.max()) == pytest.approx(vol.trunc) and float(h.min()) < vol.trunc


def test_tsdf_hull_carving_takes_back_what_the_band_fattened_past_the_silhouettes():
    """The same slab seen by 24 views at 128 px: the symmetric band fattens it by more than a voxel;
    carving the fused band with the masks' background (one view suffices, no erosion) brings it back
    within half a voxel of its thickness, a 1-px erosion carves less, and off leaves the volume as it was."""
    from stages.sdf.warmstart import fuse_tsdf, sample_volume
    data, xs = _slab_rays(res=128, views=24), torch.linspace(-0.3, 0.3, 601)
    pts = torch.stack([xs, torch.full_like(xs, 0.2), torch.full_like(xs, 0.1)], -1)
    extent, vols = {}, {}
    for views, erode in ((0, 0), (1, 0), (1, 1)):
        vols[views, erode] = vol = fuse_tsdf(data, Params(tsdf_voxels=64, tsdf_hull_views=views, tsdf_hull_erode_px=erode))
        inside = xs[sample_volume(vol, pts) < 0]
        extent[views, erode] = float(inside.max() - inside.min())
    voxel = vols[0, 0].voxel
    assert extent[0, 0] > 0.06 + 1.25 * voxel and abs(extent[1, 0] - 0.06) < 0.5 * voxel, extent
    assert extent[1, 0] < extent[1, 1] <= extent[0, 0], extent
    assert torch.equal(vols[0, 0].values, fuse_tsdf(data, Params(tsdf_voxels=64)).values)


def test_tsdf_free_views_closes_the_streak_one_overshooting_view_hollows_through_a_solid_box():
    """A box 0.8 thick seen by 12 views with exact depth, except that one view's (from about +x) overshoots
    by 0.5 into the box: Open3D marks everything in front of that depth free, and no other view speaks
    that deep behind its surface, so a streak of free voxels runs into the box beyond the band. Asking 2
    views for free space inside the visual hull makes the streak solid again and leaves the outside as
    it was."""
    from stages.sdf.warmstart import fuse_tsdf
    data = _slab_rays(half=0.4, res=48, views=12)
    first = slice(0, 48 * 48)
    data.depth[first] = torch.where(data.depth[first] > 0, data.depth[first] + 0.5, data.depth[first])
    vols = {k: fuse_tsdf(data, Params(tsdf_voxels=64, tsdf_free_views=k)) for k in (0, 2)}
    c = (torch.arange(64) + 0.5) * (2 / 64) - 1
    z, y, x = torch.meshgrid(c, c, c, indexing="ij")
    # between the band of the +x face and that of the overshot depth (at x = -0.1)
    deep = (x > 0.05) & (x < 0.25) & (y.abs() < 0.35) & (z.abs() < 0.35)
    outside = (x.abs() > 0.6) | (y.abs() > 0.65) | (z.abs() > 0.65)
    assert int((vols[0].values[deep] > 0).sum()) > 20                             # the streak
    assert int((vols[2].values[deep] > 0).sum()) == 0
    assert torch.equal(vols[0].values[outside], vols[2].values[outside])
    assert torch.equal(vols[0].values, fuse_tsdf(data, Params(tsdf_voxels=64)).values)


def test_open_directions_open_what_hangs_under_an_unseen_bottom_and_keep_a_walled_interior():
    """A box whose walls and lid are fused (inside side known), its bottom unseen, standing over an
    unseen pocket that free space surrounds: the box's interior is open only downwards (1), the pocket
    under it in five directions, a fully walled cell in none."""
    from stages.sdf.warmstart import open_directions
    r = 12
    unknown = torch.zeros(r, r, r, dtype=torch.bool)            # [z, y, x]
    free = torch.ones(r, r, r, dtype=torch.bool)
    free[4:10, 3:9, 3:9] = False                                  # the box: walls + lid, known inside
    unknown[4:9, 4:8, 4:8] = True                                 # its interior, open at the bottom (z = 4)
    free[4, 4:8, 4:8] = False
    unknown[4, 4:8, 4:8] = True                                   # the bottom wall is unseen
    unknown[1:4, 4:8, 4:8] = True                                 # the pocket below, free around it
    n = open_directions(unknown, free)
    assert int(n[6, 5, 5]) == 1 and int(n[2, 5, 5]) == 5, (n[6, 5, 5], n[2, 5, 5])
    walled = torch.zeros(5, 5, 5, dtype=torch.bool)
    walled[2, 2, 2] = True
    assert int(open_directions(walled, torch.zeros(5, 5, 5, dtype=torch.bool))[2, 2, 2]) == 0
    assert int(open_directions(walled, torch.ones(5, 5, 5, dtype=torch.bool))[2, 2, 2]) == 6


def test_tsdf_unseen_voxels_are_free_unless_behind_a_seen_surface_with_a_background_model(tmp_path):
    """No outlining masks, one view: what lies behind the sphere in that view is solid; what no
    confident depth ray reaches (beside the sphere, in sky pixels) is solid for the constant
    background (the old rule) and free with the background model, so no ball closes at the sphere."""
    from stages.sdf.rays import load_inputs
    from stages.sdf.warmstart import fuse_tsdf, sample_volume
    sc = make_sphere_scene(tmp_path, views=8, res=48)
    data, _ = load_inputs(sc["images"], sc["cameras"], sc["depth"], None, None, 0)
    data.train_views = [0]                                         # the camera at (2.4, 0, 0)
    pts = torch.tensor([[-0.7, 0.0, 0.0], [0.0, 0.0, 0.9], [0.0, 0.85, 0.0]])
    old = sample_volume(fuse_tsdf(data, Params(tsdf_voxels=64, background="constant")), pts)
    new = sample_volume(fuse_tsdf(data, Params(tsdf_voxels=64, background="nerf")), pts)
    assert float(old[0]) == -1.0 and float(new[0]) == -1.0        # in the sphere's shadow
    assert float(old[1]) == -1.0 and float(old[2]) == -1.0
    assert float(new[1]) == 1.0 and float(new[2]) == 1.0          # no depth ray reaches them


def test_occupancy_refresh_rechecks_only_near_the_surface():
    occ = OccupancyGrid(32)
    occ.refresh(_Ball(0.5), band=0.02)
    first, full = occ.evaluated, occ.occ.clone()
    assert first == 32 ** 3                                   # the first refresh sees every cell
    occ.refresh(_Ball(0.5), band=0.02, gen=torch.Generator().manual_seed(0))
    assert occ.evaluated < 0.5 * first and torch.equal(occ.occ, full)   # same shell, far fewer cells
    occ.refresh(_Ball(0.55), band=0.02, gen=torch.Generator().manual_seed(0))
    r = occ.centres()[occ.occ.reshape(-1)].norm(dim=-1)
    assert float((r - 0.55).abs().max()) < 0.02 + 3 ** 0.5 / 32 + 1e-6   # it follows a moved surface


def test_patch_ncc_is_near_one_on_the_true_surface_and_drops_off_it(tmp_path):
    """SparseNeuS patch loss on an exact textured sphere: local planes on the true surface map the
    reference patches onto the same texture in the sources; a surface moved along the rays does not."""
    from stages.sdf.losses import PatchViews, patch_term
    from stages.sdf.rays import load_inputs, rays_for
    sc = make_sphere_scene(tmp_path, views=12, res=96)
    data, _ = load_inputs(sc["images"], sc["cameras"], sc["depth"], sc["masks"], None, 0)
    views = PatchViews.build(data, 4)
    h, w = data.sizes[0]
    sel = torch.arange(data.offsets[0], data.offsets[1])
    sel = sel[(data.depth[sel] > 0)]
    sel = sel[torch.randperm(sel.numel(), generator=torch.Generator().manual_seed(0))[:200]]
    o, d, zc = rays_for(data, sel)
    t_true = data.depth[sel] / zc
    q = o + d * t_true[:, None]
    n = q / q.norm(dim=-1, keepdim=True)
    loss = {dt: float(patch_term(t_true + dt, n, sel, o, d, data, views, 5, max_rays=200))
            for dt in (-0.1, -0.05, 0.0, 0.05, 0.1)}
    assert loss[0.0] < 0.15, loss                                       # NCC ~0.9 on the true surface
    assert min(loss[-0.05], loss[0.05]) > loss[0.0] and min(loss[-0.1], loss[0.1]) > loss[0.0] + 0.05, loss


def test_batched_patch_term_matches_a_per_ray_loop_with_grid_sample(tmp_path):
    """patch_term does all rays' homographies and bilinear reads at once; a plain loop over the rays with
    F.grid_sample on each view's grey image (zero padding) gives the same loss and surface gradient."""
    import torch.nn.functional as F
    from stages.sdf.losses import MIN_PATCH_VAR, PatchViews, ncc, patch_offsets, patch_term, plane_homography
    from stages.sdf.rays import load_inputs, rays_for
    sc = make_sphere_scene(tmp_path, views=8, res=48)
    data, _ = load_inputs(sc["images"], sc["cameras"], sc["depth"], sc["masks"], None, 0)
    views = PatchViews.build(data, 3)
    uv = torch.rand(500, 2) * 60 - 6                                   # reads in and off the 48 x 48 image
    grey = views.gray[data.offsets[2]:data.offsets[3]].reshape(data.sizes[2])
    ref = F.grid_sample(grey[None, None], (uv / 48 * 2 - 1).reshape(1, 1, -1, 2), align_corners=False).reshape(-1)
    assert torch.allclose(views.sample(torch.full((500,), 2), uv), ref, atol=1e-5)
    sel = torch.nonzero(data.depth > 0).squeeze(1)
    sel = sel[torch.randperm(sel.numel(), generator=torch.Generator().manual_seed(1))[:80]]
    o, d, zc = rays_for(data, sel)
    t = (data.depth[sel] / zc + 0.01 * torch.randn(sel.numel(), generator=torch.Generator().manual_seed(2)))
    t.requires_grad_(True)
    q = o + d * t[:, None]
    n = (q / q.norm(dim=-1, keepdim=True)).detach()
    got = patch_term(t, n, sel, o, d, data, views, 5, max_rays=80)
    per_view: dict[int, list] = {}
    for i in range(sel.numel()):
        v = int(data.view[sel[i]])
        pr = data.uv[sel[i]][None] + patch_offsets(5)
        img = lambda u: views.gray[data.offsets[u]:data.offsets[u + 1]].reshape(data.sizes[u])
        read = lambda u, xy: F.grid_sample(img(u)[None, None], (xy / 48 * 2 - 1)[None, None], align_corners=False).reshape(-1)
        rp = read(v, pr)
        scores = []
        for s in views.sources[v].tolist():
            H = plane_homography(data.K[v], data.K[s], data.cam[v], data.cam[s], q[i:i + 1], n[i:i + 1])[0]
            ps = torch.cat([pr, torch.ones(25, 1)], -1) @ H.T
            xy = ps[:, :2] / ps[:, 2:].clamp_min(1e-6)
            inside = bool(((xy > 0) & (xy < 48)).all())
            scores.append(ncc(rp, read(s, xy)) if inside else torch.tensor(-1.0))
        loss = 1 - torch.stack(scores).topk(2).values.mean()
        per_view.setdefault(v, []).append((loss, bool(rp.var() > MIN_PATCH_VAR)))
    want = sum(len(r) * (torch.stack([x for x, ok in r if ok]).mean() if any(ok for _, ok in r) else 0.0)
               for r in per_view.values()) / sel.numel()
    assert float(got.detach()) == pytest.approx(float(want.detach()), abs=1e-5) and 0.0 < float(got.detach()) < 1.0
    g_got, g_want = torch.autograd.grad(got, t, retain_graph=True)[0], torch.autograd.grad(want, t)[0]
    assert torch.allclose(g_got, g_want, atol=1e-5) and float(g_want.abs().max()) > 1e-3


class _BallNet(torch.nn.Module):
    """A stand-in for SDFNetwork: the SDF of a ball of radius r with one learnable offset (sdf - b)."""

    def __init__(self, r):
        super().__init__()
        self.r = r
        self.b = torch.nn.Parameter(torch.tensor(0.0))

    def sdf_only(self, fused, x):
        return x.norm(dim=-1) - self.r - self.b


def test_surface_points_are_the_first_hit_and_carry_the_gradient():
    from stages.sdf.render import surface_points
    net = _BallNet(0.5)
    o = torch.tensor([[0.0, -2.0, 0.0], [0.2, -2.0, 0.1], [0.0, -2.0, 0.9]])
    d = torch.nn.functional.normalize(torch.tensor([[0.0, 1.0, 0.0], [0.0, 1.0, 0.02], [0.0, 1.0, 0.0]]), dim=-1)
    occ = OccupancyGrid(64)
    occ.refresh(lambda x: net.sdf_only(None, x), band=0.05)
    t, n, ok = surface_points(net, None, o, d, Params(), occ, torch.Generator().manual_seed(0))
    assert ok.tolist() == [True, True, False]                     # the third ray misses the ball
    b = (o * d).sum(-1)
    t_true = -b - torch.sqrt(b * b - (o * o).sum(-1) + 0.25)
    assert torch.allclose(t[:2], t_true[:2], atol=1e-4)
    q = o[:2] + d[:2] * t_true[:2, None]
    assert torch.allclose(n[:2], q / q.norm(dim=-1, keepdim=True), atol=1e-4)
    t[:2].sum().backward()                                         # d t / d b: a larger ball is met earlier
    assert float(net.b.grad) < 0


def test_the_surface_search_draws_patch_samples_or_with_the_background_model_patch_samples_nerf(monkeypatch):
    import stages.sdf.render as R
    drawn = []
    real = R.coarse_samples
    monkeypatch.setattr(R, "coarse_samples", lambda o, d, near, far, n, *a, **k: drawn.append(n) or real(o, d, near, far, n, *a, **k))
    net = _BallNet(0.5)
    o, d = torch.tensor([[0.0, -2.0, 0.0]]), torch.tensor([[0.0, 1.0, 0.0]])
    for bg, want in (("constant", 7), ("nerf", 11)):
        p = Params(patch_samples=7, patch_samples_nerf=11, background=bg)
        assert p.search_samples == want
        t, _, ok = R.surface_points(net, None, o, d, p, None, torch.Generator().manual_seed(0))
        assert drawn[-1] == want and bool(ok[0]) and abs(float(t[0]) - 1.5) < 1e-3
    assert Params(background="nerf").search_samples == 32 and Params(background="constant").search_samples == 16


def test_positional_encoding_is_the_nerf_encoding_and_the_sdf_row_is_column_0():
    from stages.sdf.model import positional_encoding
    x = torch.randn(500, 3)
    ref = torch.cat([x] + [f(x * 2.0 ** k) for k in range(6) for f in (torch.sin, torch.cos)], -1)
    assert torch.equal(positional_encoding(x, 6), ref)                 # x, sin 2^k x, cos 2^k x, k = 0..5
    assert torch.equal(positional_encoding(x, 0), x)
    net = SDFNetwork(Params(plane_res=16, fine_levels=(32,), unet_base=4), 0)
    with torch.no_grad():
        net.sdf.last.weight.normal_(0.0, 0.1)                          # a field other than the init sphere
        fused = net.fused_planes()
        q = torch.rand(500, 3) * 2 - 1
        full = net.sdf_and_feature(fused, q)
        assert torch.allclose(net.sdf_only(fused, q), full[:, 0], atol=1e-6)
        assert torch.allclose(ExportedSDF(net)(q), full[:, 0], atol=1e-6)
