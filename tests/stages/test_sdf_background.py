"""sdf background model: the inverted-sphere map and samples (exact answers), the compositing rule,
the auto choice from the masks, that the NeRF learns what a constant colour cannot, and a fit with it."""
from __future__ import annotations

from dataclasses import replace

import torch

from stages.common.io import read_index, write_json
from stages.sdf import Params, choose_background, fit_sdf
from stages.sdf.background import (BackgroundNeRF, contract, inverted_sphere, render_background, sample_inverse,
                                   start_distance)
from stages.sdf.model import SDFNetwork
from stages.sdf.rays import build_pools, load_inputs, near_far_sphere
from stages.sdf.render import render_rays

from .test_sdf import QUICK, make_sphere_scene


def _rays(n: int, gen: torch.Generator) -> tuple[torch.Tensor, torch.Tensor]:
    o = torch.nn.functional.normalize(torch.randn(n, 3, generator=gen), dim=-1) * 2.5
    d = torch.nn.functional.normalize(-o + 1.5 * torch.randn(n, 3, generator=gen), dim=-1)
    return o, d


def test_inverted_sphere_maps_the_outside_into_the_unit_ball():
    x = torch.tensor([[2.0, 0, 0], [0, -10.0, 0], [0.3, 0.4, 0.0]])
    y = inverted_sphere(x)
    assert torch.allclose(y[0], torch.tensor([1.0, 0, 0, 0.5]))
    assert torch.allclose(y[1], torch.tensor([0, -1.0, 0, 0.1]))
    assert torch.allclose(y[2], torch.tensor([0.3, 0.4, 0.0, 1.0]))    # inside: clamped to |x| = 1


def test_contraction_keeps_the_direction_and_maps_the_outside_into_the_shell_half_to_one():
    x = torch.tensor([[1.0, 0, 0], [0, -2.0, 0], [0, 0, 1e6], [0.3, 0.4, 0.0]])
    y = contract(x)
    assert torch.allclose(y[0], torch.tensor([0.5, 0, 0]))              # the sphere: radius 0.5
    assert torch.allclose(y[1], torch.tensor([0, -0.75, 0]))            # 1 - 1 / (2 * 2)
    assert torch.allclose(y[2], torch.tensor([0, 0, 1.0]), atol=1e-6)   # infinity: radius 1
    assert torch.allclose(y[3], torch.tensor([0.15, 0.2, 0.0]))       # inside (never sampled): x / 2


def test_background_planes_hold_a_fine_texture_the_encoding_blurs():
    """A wall of fine stripes 2 units away: the MLP with planes over the contracted coordinates fits it
    to well under half the MLP alone's error in the same steps."""
    losses = {}
    for res in (0, 128):
        gen = torch.Generator().manual_seed(3)
        torch.manual_seed(0)
        bg = BackgroundNeRF(32, 2, plane_res=res, plane_channels=4)
        planes = [bg.planes] if bg.planes is not None else []
        if planes:
            bg.planes_on.fill_(True)
        opt = torch.optim.Adam([{"params": [t for t in bg.parameters() if not any(t is q for q in planes)], "lr": 5e-3},
                                {"params": planes, "lr": 1e-2}])
        for _ in range(200):
            o = torch.zeros(512, 3)
            o[:, 2] = -2.5
            u = torch.rand(512, 2, generator=gen) * 2 - 1                  # a wall at z = 2 seen from z = -2.5
            d = torch.nn.functional.normalize(torch.cat([u * 2.25, torch.full((512, 1), 4.5)], -1), dim=-1)
            _, far, hit = near_far_sphere(o, d, 1.0)
            x = o + d * (4.5 / d[:, 2:3])
            target = (0.5 + 0.4 * torch.sign(torch.sin(12.0 * x[:, :1]))).expand(512, 3)
            col = render_background(bg, o, d, start_distance(o, d, far, hit), 8, torch.full((3,), 0.5), gen, False)
            loss = ((col - target) ** 2).mean()
            opt.zero_grad(); loss.backward(); opt.step()
        losses[res] = float(loss.detach())
    assert losses[128] < 0.5 * losses[0], losses


def test_the_network_builds_the_background_planes_the_params_ask_for():
    net = SDFNetwork(Params(**{**QUICK, "background": "nerf", "bg_plane_res": 24, "bg_plane_channels": 3}), 4)
    bg = net.background
    assert bg.planes.shape == (3, 3, 24, 24) and bg.dir_freqs == 4 and bg.pos_freqs == Params().bg_freqs
    groups = {g["name"]: g for g in net.param_groups(net.params)}
    assert any(t is bg.planes for t in groups["appearance"]["params"])
    assert not any(t is bg.planes for t in net.geometry_parameters())
    assert SDFNetwork(Params(**{**QUICK, "background": "nerf", "bg_plane_res": 0}), 4).background.planes is None
    # silent until the refinement switches them on, and the switch changes nothing at first
    gen = torch.Generator().manual_seed(0)
    o, d = _rays(64, gen)
    _, far, hit = near_far_sphere(o, d, 1.0)
    t0 = start_distance(o, d, far, hit)
    off = render_background(bg, o, d, t0, 6, torch.zeros(3), None, True)
    net.texture_on()
    assert bool(bg.planes_on) and bool(net.appearance_on)
    assert torch.equal(render_background(bg, o, d, t0, 6, torch.zeros(3), None, True), off)


def test_background_planes_leave_the_geometry_of_the_fit_as_it_was(tmp_path):
    """They act in the colour refinement only: the SDF's weights after a fit with them are those without."""
    sc = make_sphere_scene(tmp_path / "scene", views=8, res=24)
    sds = {}
    for res in (0, 16):
        p = Params(**{**QUICK, "background": "nerf", "bg_hidden": 16, "bg_layers": 1, "bg_samples": 4,
                      "color_steps": 3, "color_rays": 64, "appearance_res": 16, "bg_plane_res": res})
        fit_sdf(images=sc["images"], cameras=sc["cameras"], depth=sc["depth"], wavelet=sc["wavelet"], masks=None,
                inpainted=None, out_model=tmp_path / f"m{res}", out_figures=tmp_path / f"f{res}", params=p,
                log=lambda s: None)
        sds[res] = torch.load(tmp_path / f"m{res}" / "model.pt", weights_only=False)["state_dict"]
    geometry = [k for k in sds[0] if k.startswith(("sdf.", "planes", "fine.", "unet.", "variance"))]
    assert len(geometry) > 5 and all(torch.equal(sds[0][k], sds[16][k]) for k in geometry)
    assert bool(sds[16]["background.planes_on"]) and sds[16]["background.plane_in.weight"].abs().sum() > 0
    assert not torch.equal(sds[0]["background.trunk.0.weight"], sds[16]["background.trunk.0.weight"])  # refined


def test_background_samples_run_outward_evenly_in_inverse_distance():
    gen = torch.Generator().manual_seed(0)
    o, d = _rays(256, gen)
    near, far, hit = near_far_sphere(o, d, 1.0)
    assert hit.any() and (~hit).any()
    t0 = start_distance(o, d, far, hit)
    t = sample_inverse(t0, o, d, 8, None, deterministic=True)
    r = (o[:, None] + d[:, None] * t[..., None]).norm(dim=-1)
    assert bool((t >= t0[:, None] - 1e-5).all())
    assert bool((r >= 1.0 - 1e-4).all()) and bool((r[:, 1:] > r[:, :-1]).all())
    inv = 1.0 / r
    step = inv[:, :-1] - inv[:, 1:]
    assert torch.allclose(step, step[:, :1].expand_as(step), atol=1e-3)     # even in 1/|x|
    r0 = (o + d * t0[:, None]).norm(dim=-1).clamp_min(1.0)
    assert torch.allclose(inv[:, 0], (1 - 0.5 / 8) / r0, atol=1e-4)       # cell centres from 1/r0 to 0


class _Opaque(torch.nn.Module):
    """A background of colour c, opaque from the first sample on."""

    def __init__(self, c):
        super().__init__()
        self.c = torch.tensor(c)

    def forward(self, x, d):
        return torch.full((x.shape[0],), 1e4), self.c.expand(x.shape[0], 3)


def test_composite_is_the_background_where_the_sdf_is_empty():
    gen = torch.Generator().manual_seed(1)
    o, d = _rays(64, gen)
    _, far, hit = near_far_sphere(o, d, 1.0)
    col = render_background(_Opaque([0.2, 0.4, 0.6]), o, d, start_distance(o, d, far, hit), 4,
                            torch.tensor([1.0, 0.0, 0.0]), None, True)
    assert torch.allclose(col, torch.tensor([0.2, 0.4, 0.6]).expand(64, 3), atol=1e-5)
    # through the network: far from the surface the SDF is transparent, so the colour is the background's
    p = Params(**{**QUICK, "background": "nerf", "no_wavelet": True})
    torch.manual_seed(0)
    net = SDFNetwork(p, 4)
    net.background = _Opaque([0.2, 0.4, 0.6])
    miss = ~hit
    r = render_rays(net, net.fused_planes(), o[miss], d[miss], p, None, deterministic=True, need_graph=False)
    assert torch.allclose(r.color, torch.tensor([0.2, 0.4, 0.6]).expand(int(miss.sum()), 3), atol=1e-5)


def test_background_nerf_learns_a_view_dependent_backdrop_a_constant_cannot():
    """A sky-like backdrop (colour from the direction): the NeRF gets well below the best constant."""
    gen = torch.Generator().manual_seed(2)
    torch.manual_seed(0)
    bg = BackgroundNeRF(32, 2)
    opt = torch.optim.Adam(bg.parameters(), lr=5e-3)
    const = torch.tensor([0.5, 0.5, 0.5])
    for _ in range(150):
        o, d = _rays(256, gen)
        _, far, hit = near_far_sphere(o, d, 1.0)
        target = torch.stack([0.5 + 0.4 * d[:, 2], 0.5 + 0.3 * d[:, 0], 0.6 - 0.3 * d[:, 1]], -1)
        col = render_background(bg, o, d, start_distance(o, d, far, hit), 8, const, gen, False)
        loss = ((col - target) ** 2).mean()
        opt.zero_grad(); loss.backward(); opt.step()
    best_constant = float(((target - target.mean(0)) ** 2).mean())
    assert float(loss.detach()) < 0.25 * best_constant, (float(loss.detach()), best_constant)


def test_auto_background_follows_the_masks(tmp_path):
    p = Params()
    sc = make_sphere_scene(tmp_path / "scene", views=2, res=8)
    assert choose_background(p, sc["masks"])[0].background == "constant"       # a mask_set that does not say
    assert choose_background(p, None)[0].background == "nerf"                   # no masks at all
    idx = read_index(sc["masks"])
    for found, want in (("dark", "constant"), ("user", "constant"), ("sky", "nerf"), ("backdrop", "nerf"),
                        ("none", "nerf")):
        write_json(sc["masks"] / "index.json", {**idx, "background": found})
        q, why = choose_background(p, sc["masks"])
        assert q.background == want and found in why, (found, q.background, why)
    write_json(sc["masks"] / "index.json", {**idx, "background": "dark", "background_share": 0.025,
                                            "outlines_object": False})    # the masks stage: a backdrop in the corners
    q, why = choose_background(p, sc["masks"])
    assert q.background == "nerf" and "2.5 %" in why and "not an outline" in why, why
    assert choose_background(replace(p, background="constant"), None)[0].background == "constant"   # set wins


def test_pools_keep_rays_that_pass_the_sphere_by_only_with_a_background_model(tmp_path):
    sc = make_sphere_scene(tmp_path / "scene", views=4, res=16)
    data, _ = load_inputs(sc["images"], sc["cameras"], None, None, None, 0)
    build_pools(data, 0.3)
    n_hit = data.fg_pool.numel()
    build_pools(data, 0.3, beyond=True)
    assert data.fg_pool.numel() == data.view.numel() > n_hit


def test_fit_with_the_background_nerf_runs_and_scores_the_whole_image(tmp_path):
    sc = make_sphere_scene(tmp_path / "scene", views=8, res=24)
    p = Params(**{**QUICK, "background": "nerf", "bg_hidden": 16, "bg_layers": 1, "bg_samples": 4,
                  "color_steps": 4, "color_rays": 64, "appearance_res": 32})          # auto: refined with the NeRF
    idx = fit_sdf(images=sc["images"], cameras=sc["cameras"], depth=sc["depth"], wavelet=sc["wavelet"], masks=None,
                  inpainted=None, out_model=tmp_path / "m", out_figures=tmp_path / "f", params=p, log=lambda s: None)
    assert idx["config"]["params"]["background"] == "nerf" and idx["heldout"]["region"] == "image"
    sd = torch.load(tmp_path / "m" / "model.pt", weights_only=False)["state_dict"]
    assert any(k.startswith("background.") for k in sd)
    assert idx["budget"]["color_steps"] == 4 and bool(sd["appearance_on"]) and "appearance.planes" in sd


def _backdrop_masks(sc: dict) -> None:
    """Turn the sphere scene's mask_set into one a masks stage wrote for a backdrop: the object masks
    cover only half of each view (wrong on purpose) and a 4x4 block per view is a distractor."""
    import numpy as np
    from stages.common.io import write_mask
    idx = read_index(sc["masks"])
    dis = []
    for e in idx["masks"]:
        m = np.zeros((e["height"], e["width"]), bool)
        m[:, : e["width"] // 2] = True
        write_mask(sc["masks"] / e["file"], m)
        d = np.zeros_like(m)
        d[:4, -4:] = True
        write_mask(sc["masks"] / f"{e['id']}.distractors.png", d)
        dis.append({"id": e["id"], "file": f"{e['id']}.distractors.png", "width": e["width"], "height": e["height"]})
    write_json(sc["masks"] / "index.json", {**idx, "distractors": dis, "background": "backdrop", "source": "computed"})


def test_a_rendered_background_trusts_only_the_distractor_masks(tmp_path):
    """With background nerf the masks' background is not masked: every pixel trains but the distractors,
    and there is no mask loss; the depth stage likewise keeps every pixel but the distractors."""
    from stages.common.io import MaskSet
    from stages.depth.views import load_views
    from stages.sdf.losses import PatchViews  # noqa: F401
    from stages.sdf.render import OccupancyGrid
    from stages.sdf.train import neus_step
    sc = make_sphere_scene(tmp_path / "scene", views=4, res=16)
    _backdrop_masks(sc)
    assert not MaskSet.read(sc["masks"]).outlines_object
    data, _ = load_inputs(sc["images"], sc["cameras"], None, sc["masks"], None, 0, distractors_only=True)
    m = data.mask.reshape(4, 16, 16)
    assert bool((m[:, :4, -4:] == -1).all()) and int((m == 1).sum()) == 4 * (256 - 16)
    build_pools(data, 1.0, beyond=True)
    assert data.fg_pool.numel() == 4 * (256 - 16) and data.bg_pool.numel() == 0
    p = Params(**{**QUICK, "background": "nerf", "w_patch": 0.0, "no_wavelet": True})
    torch.manual_seed(0)
    terms, _, _ = neus_step(SDFNetwork(p, 4), data, p, torch.Generator().manual_seed(0), torch.device("cpu"),
                            1.0, OccupancyGrid(16), False, None)
    assert "mask" not in terms and "color" in terms
    # the constant background keeps the masks as they are, and their loss
    data, _ = load_inputs(sc["images"], sc["cameras"], None, sc["masks"], None, 0)
    assert int((data.mask == 0).sum()) > 0
    build_pools(data, 1.0)
    q = replace(p, background="constant")
    terms, _, _ = neus_step(SDFNetwork(q, 4), data, q, torch.Generator().manual_seed(0), torch.device("cpu"),
                            1.0, OccupancyGrid(16), False, None)
    assert "mask" in terms
    views, _ = load_views(sc["images"], sc["cameras"], sc["masks"])
    assert all(int(v.mask.sum()) == 256 - 16 and not v.mask[:4, -4:].any() for v in views)


def test_masks_outline_the_object_only_where_the_stage_says_so(tmp_path):
    from stages.common.io import MaskSet
    sc = make_sphere_scene(tmp_path / "scene", views=2, res=8)
    idx = read_index(sc["masks"])
    for found, want in ((None, True), ("dark", True), ("user", True), ("sky", False), ("backdrop", False),
                        ("none", False)):
        write_json(sc["masks"] / "index.json", {**idx, **({"background": found} if found else {})})
        assert MaskSet.read(sc["masks"]).outlines_object is want, found


def test_composite_depth_puts_a_missing_surface_at_the_sphere_exit():
    """depth_full = sum w t + (1 - opacity) far: the surface's distance where the SDF is opaque, the
    sphere's exit where it is empty, so the depth prior asks for opacity (no mask loss with a NeRF)."""
    from .test_sdf import _Plane
    net = _Plane(2000.0)                      # the plane x = 0.2, inside for x > 0.2
    p = Params(**{**QUICK, "n_coarse": 64, "n_importance": 32})
    o = torch.tensor([[-2.0, 0.0, 0.0], [-0.5, -2.0, 0.0]])
    d = torch.tensor([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]])
    r = render_rays(net, None, o, d, p, None, deterministic=True, need_graph=False)
    assert float(r.opacity[0]) > 0.99 and abs(float(r.depth_full[0]) - 2.2) < 0.02
    _, far, _ = near_far_sphere(o, d, 1.0)
    assert float(r.opacity[1]) < 1e-3 and abs(float(r.depth_full[1]) - float(far[1])) < 1e-3


def test_warm_start_fits_the_background_on_rays_that_pass_the_sphere_by(tmp_path):
    from stages.sdf.train import warm_step
    from stages.sdf.warmstart import fuse_tsdf
    sc = make_sphere_scene(tmp_path / "scene", views=4, res=16)
    data, _ = load_inputs(sc["images"], sc["cameras"], sc["depth"], None, None, 0)
    build_pools(data, 0.6, beyond=True)
    assert data.out_pool.numel() > 0
    p = Params(**{**QUICK, "background": "nerf", "no_wavelet": True})
    torch.manual_seed(0)
    net = SDFNetwork(p, 4)
    vol = fuse_tsdf(data, p)
    terms = warm_step(net, vol, data, p, torch.Generator().manual_seed(0), torch.device("cpu"), False)
    assert "background" in terms and "tsdf" in terms
    terms["background"].backward()
    assert net.background.sigma.weight.grad.abs().sum() > 0
    q = replace(p, background="constant")
    assert "background" not in warm_step(SDFNetwork(q, 4), vol, data, q, torch.Generator().manual_seed(0),
                                         torch.device("cpu"), False)
