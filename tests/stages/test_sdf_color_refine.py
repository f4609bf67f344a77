"""sdf colour refinement: the appearance planes start silent, the auto switch follows the background
model, the refinement leaves the surface and s exactly as the fit left them while the colours learn,
a resumed refinement matches an uninterrupted one, and on a textured sphere it fits texture the
colour head alone does not."""
from __future__ import annotations

import numpy as np
import torch

from stages.common.cameras import Camera, look_at, write_camera_set
from stages.common.io import write_image_set
from stages.sdf import Params, fit_sdf
from stages.sdf.model import SDFNetwork

from .test_sdf import QUICK, _fit_steps, make_sphere_scene

REFINE = {**QUICK, "color_refine": "on", "color_steps": 4, "color_rays": 64, "appearance_res": 32,
          "appearance_channels": 4}


def test_appearance_planes_start_silent_and_sit_outside_the_geometry():
    p = Params(**REFINE)
    torch.manual_seed(0)
    net = SDFNetwork(p, 4)
    torch.manual_seed(0)
    plain = SDFNetwork(Params(**QUICK), 4)                 # without the planes: the same init draws
    for k, v in plain.state_dict().items():
        assert torch.equal(v, net.state_dict()[k]), k
    gen = torch.Generator().manual_seed(1)
    x, d, n = (torch.nn.functional.normalize(torch.randn(50, 3, generator=gen), dim=-1) for _ in range(3))
    f = torch.randn(50, p.feature_dim, generator=gen)
    off = net.radiance(x * 0.5, d, n, f)
    net.appearance_on.fill_(True)
    assert torch.equal(net.radiance(x * 0.5, d, n, f), off)          # output layer starts at 0
    app = {id(t) for t in net.appearance.parameters()}
    assert not app & {id(t) for t in net.geometry_parameters()}
    groups = {g["name"]: g for g in net.param_groups(p)}
    assert groups["appearance"]["params"] == [net.appearance.planes] and not groups["appearance"]["geometry"]
    assert groups["appearance"]["base_lr"] == p.lr_appearance
    with torch.no_grad():
        net.appearance.out.bias.fill_(1.0)
    assert not torch.equal(net.radiance(x * 0.5, d, n, f), off)      # switched on, it adds to the logits
    net.appearance_on.fill_(False)
    assert torch.equal(net.radiance(x * 0.5, d, n, f), off)


def test_draw_from_pools_is_the_draw_from_their_concatenation():
    from stages.sdf.train import draw_from_pools
    a, b = torch.arange(5), torch.arange(100, 103)
    got = draw_from_pools(a, b, 400, torch.Generator().manual_seed(3))
    j = torch.randint(0, 8, (400,), generator=torch.Generator().manual_seed(3))
    assert torch.equal(got, torch.cat([a, b])[j])                     # same draws, same entries
    assert torch.equal(draw_from_pools(a, b[:0], 50, torch.Generator().manual_seed(1)),
                       a[torch.randint(0, 5, (50,), generator=torch.Generator().manual_seed(1))])


def test_refine_steps_follow_the_switch_and_auto_the_background_model():
    assert Params(color_refine="auto", background="nerf").refine_steps == 300
    assert Params(color_refine="auto", background="constant").refine_steps == 0
    assert Params(color_refine="on", background="constant", color_steps=7).refine_steps == 7
    assert Params(color_refine="off", background="nerf").refine_steps == 0
    assert Params(**QUICK).refine_steps == 0                          # masked test scene: auto is off


def test_refinement_holds_the_surface_and_s_while_the_colour_and_appearance_learn(tmp_path):
    sc = make_sphere_scene(tmp_path / "scene", views=6, res=16)
    p = Params(**REFINE)
    fit_end = p.warm_steps + p.iterations
    a = _fit_steps(sc, p, fit_end)
    b = _fit_steps(sc, p)
    assert b.step == fit_end + p.color_steps
    after = [c["phase"] for c in b.curve if c["step"] > fit_end]
    assert after and set(after) == {"color"} and "color" not in {c["phase"] for c in a.curve}
    colour = [k for k in a.model if k.startswith(("color.", "appearance.", "bg_color"))]
    geometry = [k for k in a.model if k not in colour and a.model[k].is_floating_point()]
    assert "planes" in geometry and "variance" in geometry and "appearance.planes" in colour
    for k in geometry:
        assert torch.equal(a.model[k], b.model[k]), k                 # the surface and s as the fit left them
    assert not bool(a.model["appearance_on"]) and bool(b.model["appearance_on"])
    assert not torch.equal(a.model["appearance.planes"], b.model["appearance.planes"])
    assert not torch.equal(a.model["color.lins.0.weight"], b.model["color.lins.0.weight"])
    # the same fit without the refinement is the refined fit's first part, step for step
    c = _fit_steps(sc, Params(**{**REFINE, "color_refine": "off"}))
    for k in c.model:
        assert torch.equal(c.model[k], a.model[k]), k


def test_resume_inside_the_refinement_matches_uninterrupted(tmp_path):
    sc = make_sphere_scene(tmp_path / "scene", views=8, res=24)
    p = Params(**{**REFINE, "color_steps": 6})                        # fit 6 + 12 steps, refinement 18 .. 24
    args = dict(images=sc["images"], cameras=sc["cameras"], depth=sc["depth"], wavelet=sc["wavelet"],
                masks=sc["masks"], inpainted=None, params=p, log=lambda s: None)
    idx = fit_sdf(out_model=tmp_path / "a", out_figures=tmp_path / "af", **args)
    assert idx["budget"]["color_steps"] == 6 and idx["budget"]["render_steps"] == p.iterations
    ck = tmp_path / "ck"; ck.mkdir()
    fit_sdf(out_model=tmp_path / "b1", out_figures=tmp_path / "b1f", checkpoint_dir=ck, stop_after=22, **args)
    assert torch.load(ck / "sdf_train.pt", weights_only=False)["step"] == 20   # a checkpoint inside the refinement
    fit_sdf(out_model=tmp_path / "b2", out_figures=tmp_path / "b2f", checkpoint_dir=ck, **args)
    sa = torch.load(tmp_path / "a" / "model.pt", weights_only=False)["state_dict"]
    sb = torch.load(tmp_path / "b2" / "model.pt", weights_only=False)["state_dict"]
    for k in sa:
        assert torch.allclose(sa[k].float(), sb[k].float(), atol=1e-6, rtol=1e-5), k


def _striped_sphere_scene(root, views: int = 10, res: int = 48, radius: float = 0.5):
    """A unit-frame sphere with 12 longitude stripes (black / white), seen by views on a ring; no masks."""
    ims, cams, ids = [], [], []
    f = res * 1.2
    K = np.array([[f, 0, res / 2], [0, f, res / 2], [0, 0, 1.0]])
    v, u = np.mgrid[0:res, 0:res] + 0.5
    for i in range(views):
        a = 2 * np.pi * i / views
        eye = np.array([2.5 * np.cos(a), 2.5 * np.sin(a), 0.6])
        cam = look_at(eye, np.zeros(3), np.array([0, 0, 1.0]))
        rays = np.stack([(u - res / 2) / f, (v - res / 2) / f, np.ones_like(u)], -1) @ cam[:3, :3]
        rays /= np.linalg.norm(rays, axis=-1, keepdims=True)
        o = -cam[:3, :3].T @ cam[:3, 3]
        b = rays @ o
        disc = b * b - (o @ o - radius ** 2)
        t = -b - np.sqrt(np.maximum(disc, 0))
        x = o + rays * t[..., None]
        stripe = (np.floor((np.arctan2(x[..., 1], x[..., 0]) + np.pi) / (2 * np.pi) * 12) % 2).astype(np.float32)
        img = np.where((disc > 0)[..., None], (0.15 + 0.7 * stripe)[..., None] * np.ones(3), 0.5)
        ims.append((img * 255).astype(np.uint8)); ids.append(f"v{i:02d}")
        cams.append(Camera(ids[-1], res, res, K, cam))
    write_image_set(root / "images", ids, ims)
    write_camera_set(root / "cameras", cams, np.eye(4))
    return root / "images", root / "cameras"


def test_refinement_fits_stripes_the_fitted_colour_head_blurs(tmp_path):
    """A sphere the SDF already holds (geometric init at the right radius, s high), its 12 stripes in
    colour: 120 refinement steps with the appearance planes beat 120 with the colour head alone."""
    from stages.sdf import prepare_fit
    from stages.sdf.train import train
    images, cameras = _striped_sphere_scene(tmp_path)
    psnr = {}
    for res in (0, 64):
        p = Params(**{**QUICK, "iterations": 0, "warm_start": False, "init_radius": 0.5, "no_depth": True, "no_wavelet": True,
                      "w_patch": 0.0, "background": "constant", "color_refine": "on", "color_steps": 120, "lr_appearance": 3e-2,
                      "color_rays": 256, "appearance_res": res, "appearance_channels": 4, "lr_mlp": 1e-2,
                      "holdout_every": 0})
        s = prepare_fit(images, cameras, None, None, None, None, p, log=lambda m: None)
        with torch.no_grad():
            s.net.variance.fill_(0.6)                                 # s = e^6 ~ 400: a crisp sphere
        st = train(s.net, s.data, s.params, None, None, s.digest, log=lambda m: None)
        psnr[res] = float(np.mean([c["psnr"] for c in st.curve[-3:]]))
    assert psnr[64] > psnr[0] + 5.0, psnr
