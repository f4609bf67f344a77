"""sdf stage, issue 16's wavelet variants: the depth-aware pixel-aligned lookup and the fine splat level
(exact answers on one synthetic view, the sphere scene's visibility, init and export)."""
from __future__ import annotations

import math

import pytest
import torch

from stages.sdf import Params, build_fine_wavelet, build_pixel_lookup, fit_sdf
from stages.sdf.model import ExportedSDF, SDFNetwork
from stages.sdf.planes import project_wavelet
from stages.sdf.rays import build_pools, load_inputs
from stages.sdf.wavelet_lookup import PixelWavelet, splat_fine

from .test_sdf import QUICK, make_sphere_scene


def _one_view(band: float = 0.05) -> PixelWavelet:
    """One camera at the origin looking down +z (f = 10 px, 20 x 20 px), a wall at z = 2 (conf 0.5 on
    the left half, 1 on the right), Z_wave = one channel ramp over the columns of a 10 x 10 map."""
    f, w = 10.0, 20
    n = torch.tensor([[2.0 / w, 0.0, -1.0], [0.0, 2.0 / w, -1.0], [0.0, 0.0, 1.0]])
    K = torch.tensor([[f, 0.0, w / 2], [0.0, f, w / 2], [0.0, 0.0, 1.0]])
    proj = (n @ K @ torch.eye(4)[:3])[None]
    depth = torch.full((1, 2, w, w), 2.0)
    depth[0, 1] = 1.0
    depth[0, 1, :, : w // 2] = 0.5
    ramp = torch.arange(10.0).repeat(10, 1)[None, None]                       # [1, 1, 10, 10], column index
    return PixelWavelet(proj, ramp, depth, band)


def test_pixel_lookup_reads_the_view_where_the_point_meets_its_depth():
    pw = _one_view()
    # x on the wall at pixel column 15 (u = 15.5 -> map column 7.75 -> bilinear 7.25 at cell centres)
    x = torch.tensor([[(15.5 - 10) / 10 * 2, 0.05, 2.0]])
    out = pw(x)
    assert out.shape == (1, 2)
    assert math.isclose(float(out[0, 1]), 1 - math.exp(-1.0), rel_tol=1e-5)        # w = conf 1 * exp(0)
    assert math.isclose(float(out[0, 0]), 7.25 * 1.0 / 1.1, rel_tol=1e-5)
    # the same pixel one band in front of the wall: w = exp(-1/2)
    x1 = x * (2.0 - 0.05) / 2.0
    w = math.exp(-0.5)
    assert math.isclose(float(pw(x1)[0, 1]), 1 - math.exp(-w), rel_tol=1e-4)
    # left half: confidence 0.5 weighs the view; far in front (free space) or behind (occluded): nothing
    xl = torch.tensor([[-0.6, 0.05, 2.0]])
    assert math.isclose(float(pw(xl)[0, 1]), 1 - math.exp(-0.5), rel_tol=1e-5)
    assert float(pw(x * 0.8).abs().max()) < 1e-6 and float(pw(x * 1.2).abs().max()) < 1e-6
    # outside the image or behind the camera: nothing
    assert float(pw(torch.tensor([[5.0, 0.0, 2.0], [0.0, 0.0, -2.0]])).abs().max()) == 0.0


def test_pixel_lookup_on_the_sphere_covers_the_surface_only(tmp_path):
    sc = make_sphere_scene(tmp_path / "scene", views=8, res=32)
    data, _ = load_inputs(sc["images"], sc["cameras"], sc["depth"], sc["masks"], None, 0)
    from stages.sdf import read_wavelet_features
    feats, _, _ = read_wavelet_features(sc["wavelet"], False)
    pw = build_pixel_lookup(data, feats, 0.02)
    assert pw.proj.shape[0] == 8 and pw.out_dim == 5
    d = torch.nn.functional.normalize(torch.randn(400, 3), dim=-1)
    d = d[d[:, 2].abs() < 0.3]                                              # the cameras ring the equator
    r = sc["radius_unit"]
    on, inside, outside = pw(d * r)[:, -1], pw(d * (r - 0.1))[:, -1], pw(d * (r + 0.1))[:, -1]
    assert float(on.median()) > 0.5
    assert float(inside.max()) < 1e-3 and float(outside.max()) < 1e-3


def test_fine_splat_standardises_kept_cells_and_cleans_the_rim():
    g = torch.linspace(-0.5, 0.5, 60)
    yy, xx = torch.meshgrid(g, g, indexing="ij")
    pts = torch.stack([xx.reshape(-1), yy.reshape(-1), torch.zeros(3600)], -1)   # a square in z = 0
    feats = (pts[:, :1] * 3 + 1)                                              # a ramp in x
    dirs = torch.tensor([[0.0, 0.0, 1.0]]).expand(3600, 3)
    zf = splat_fine(pts, feats, dirs, 16)
    assert zf.shape == (3, 2, 16, 16)
    kept = zf[0, 1] > 0
    vals = zf[0, 0][kept]
    assert abs(float(vals.mean())) < 1e-4 and abs(float(vals.std()) - 1) < 1e-3
    assert float(zf[0, 0][~kept].abs().max()) == 0.0
    # the square's points reach cells 3..12 (bilinear); the outer ring of those is emptied
    _, den = project_wavelet(pts, feats, dirs, 16, with_weights=True)
    covered = (den[0] > 0).any(1).nonzero()[:, 0]
    rows = kept.any(1).nonzero()[:, 0]
    assert (int(covered.min()), int(covered.max())) == (3, 12)
    assert (int(rows.min()), int(rows.max())) == (4, 11) and int(kept.sum()) == 64
    assert float(zf[1:].abs().max()) == 0.0                                   # xz / yz planes: |cos| = 0


@pytest.mark.parametrize("kw", [{"wavelet_lookup": "pixel"}, {"wavelet_lookup": "splat+pixel"}, {"wavelet_fine_res": 32}])
def test_variants_start_as_the_sphere_and_export_the_same_field(tmp_path, kw):
    sc = make_sphere_scene(tmp_path / "scene", views=4, res=16)
    data, _ = load_inputs(sc["images"], sc["cameras"], sc["depth"], sc["masks"], None, 0)
    build_pools(data, 1.0)
    from stages.sdf import build_wavelet_planes, read_wavelet_features
    p = Params(**{**QUICK, "plane_res": 16, **kw})
    feats, _, _ = read_wavelet_features(sc["wavelet"], False)
    z = build_wavelet_planes(data, feats, 16, 1) if p.wavelet_splat else None
    zf = build_fine_wavelet(data, feats, p.wavelet_fine, 1) if p.wavelet_fine else None
    pw = build_pixel_lookup(data, feats, p.pixel_band) if p.wavelet_pixel else None
    torch.manual_seed(0)
    net = SDFNetwork(p, 4, z, zf, pw)
    torch.manual_seed(0)
    base = SDFNetwork(Params(**{**QUICK, "plane_res": 16, "no_wavelet": True}), 4)
    x = torch.rand(300, 3) * 1.2 - 0.6
    with torch.no_grad():
        f, f0 = net.sdf_only(net.fused_planes(), x), base.sdf_only(base.fused_planes(), x)
    width = lambda m: sum(g.shape[1] for g in m.feature_parts(m.fused_planes(), x))
    extra = width(net) - width(base)
    assert extra == {"pixel": 5, "splat+pixel": 12 + 5}.get(kw.get("wavelet_lookup"), 12 + 3 * 5)   # 3 x Cw on the triplane
    assert torch.allclose(f, f0, atol=2e-3)                                   # same init: the new weights start 0
    with torch.no_grad():
        net.sdf.lins[0].weight.normal_()                                      # make the new features count
        ex = torch.jit.script(ExportedSDF(net))
        assert torch.allclose(ex(x), net.sdf_only(net.fused_planes(), x), atol=1e-5)


def test_variant_fits_run(tmp_path):
    """Both variants at once (one fit keeps the suite short): warm start, loop, export, TorchScript."""
    sc = make_sphere_scene(tmp_path / "scene", views=4, res=16)
    p = Params(**{**QUICK, "iterations": 2, "holdout_every": 0, "w_patch": 0.0, "wavelet_lookup": "splat+pixel",
                  "wavelet_fine_res": 32})
    idx = fit_sdf(images=sc["images"], cameras=sc["cameras"], depth=sc["depth"], wavelet=sc["wavelet"],
                  masks=sc["masks"], inpainted=None, out_model=tmp_path / "m", out_figures=tmp_path / "f",
                  params=p, log=lambda s: None)
    assert math.isfinite(idx["final"]["loss"]) and idx["final"]["step"] == p.iterations + p.warm_steps
    ex = torch.jit.load(str(tmp_path / "m" / "sdf.pt"))
    assert torch.isfinite(ex(torch.rand(50, 3) - 0.5)).all()
