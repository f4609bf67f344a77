"""mesh stage: the flat closure of what no camera observes (fill_unobserved) on analytic shapes."""
from __future__ import annotations

import numpy as np

from stages.common.cameras import Camera, look_at, write_camera_set
from stages.common.io import read_index, read_ply, write_json, write_mask
from stages.common.marching import sparse_marching_cubes
from stages.mesh import Params, make_mesh
from stages.mesh.cleanup import boundary_loops, fill_unobserved, observation_cosine

K = np.array([[60.0, 0, 48], [0, 60.0, 48], [0, 0, 1]])


def _ring(elevations_deg, n=10, dist=4.0):
    """(id, K, cam_from_unit, W, H) cameras on rings around the origin looking at it, z up."""
    out = []
    for e in elevations_deg:
        for i in range(n):
            a, el = 2 * np.pi * (i + 0.5 * (e > 0)) / n, np.radians(e)
            eye = dist * np.array([np.cos(el) * np.cos(a), np.cos(el) * np.sin(a), np.sin(el)])
            out.append((f"e{e}_{i}", K, look_at(eye, np.zeros(3)), 96, 96))
    return out


def _vase(x):
    """A cylinder (radius 0.5, z in [-0.2, 0.46], flat top) whose bottom a half-ellipsoid 0.25 deep
    closes instead of a flat disc: the bulge a fit draws under a bottom that no camera sees."""
    r = np.linalg.norm(x[:, :2], axis=1)
    cyl = np.maximum(np.maximum(r - 0.5, x[:, 2] - 0.46), -0.2 - x[:, 2])
    ell = (np.sqrt((x[:, 0] / 0.5) ** 2 + (x[:, 1] / 0.5) ** 2 + ((x[:, 2] + 0.2) / 0.25) ** 2) - 1) * 0.25
    return np.minimum(cyl, ell)


def _mesh(sdf, res=96):
    v, f, _ = sparse_marching_cubes(sdf, res, 16, 1.0, chunk=6)
    return v, f


def _closed(f):
    """Every directed edge has its reverse exactly once: a closed, consistently wound surface."""
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = e[:, 0] * (f.max() + 1) + e[:, 1]
    rev = e[:, 1] * (f.max() + 1) + e[:, 0]
    return len(np.unique(key)) == len(key) and np.isin(rev, key).all()


def test_boundary_loops_follow_the_winding_and_a_fan_closes_them():
    v = np.array([[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]], float)
    f = np.array([[0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7], [0, 1, 5], [0, 5, 4],
                  [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7]])
    assert _closed(f) and boundary_loops(f) == []
    open_f = f[2:]                                            # the bottom square goes
    loops = boundary_loops(open_f)
    assert len(loops) == 1 and sorted(loops[0].tolist()) == [0, 1, 2, 3]
    lp = loops[0]
    fan = np.stack([np.roll(lp, -1), lp, np.full(len(lp), 8)], 1)
    assert _closed(np.concatenate([open_f, fan]))


def test_the_unseen_bulge_under_a_vase_becomes_a_flat_bottom():
    """Cameras at 15-45 degrees above the vase never see its bottom: the bulge goes and a flat closure
    over its rim takes its place, the mesh stays closed, the walls and the top stay as they were.
    With a ring of cameras below as well, the bulge is observed and nothing changes."""
    v, f = _mesh(_vase)
    assert v[:, 2].min() < -0.43
    cams = _ring([15, 45])
    assert (observation_cosine(v, f, cams)[v[:, 2] < -0.35] < 0.3).all()
    v2, f2, removed, added = fill_unobserved(v, f, cams)
    assert removed > 0 and added > 0 and _closed(f2)
    assert v2[:, 2].min() > -0.36, v2[:, 2].min()          # the bulge reached -0.45; the rim the cameras see ends near -0.33
    fill = v2[f2[-added:]].reshape(-1, 3)
    assert np.ptp(fill[:, 2]) < 0.05                          # flat
    vol = lambda v, f: np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6
    assert vol(v, f) - vol(v2, f2) > 0.03 and vol(v2, f2) > np.pi * 0.25 * 0.66   # less bulge, all the cylinder
    up = v[:, 2] > -0.1
    assert np.isin(np.round(v[up], 6).view([("", float)] * 3), np.round(v2, 6).view([("", float)] * 3)).all()
    v3, f3, removed3, _ = fill_unobserved(v, f, _ring([15, 45, -50]))
    assert removed3 == 0 and len(f3) == len(f)


def test_a_cavity_no_camera_sees_into_is_no_bulge_and_stays():
    """An upturned cup seen only from above: its open underside is unobserved, but it is a cavity
    (its surface faces into the rim's plane, not out of it), so no lid is put over it."""
    def cup(x):
        r = np.linalg.norm(x[:, :2], axis=1)
        outer = np.maximum(r - 0.5, np.abs(x[:, 2]) - 0.4)
        inner = np.maximum(r - 0.3, np.abs(x[:, 2] + 0.15) - 0.35)
        return np.maximum(outer, -inner)
    v, f = _mesh(cup)
    cams = _ring([15, 45])
    assert (observation_cosine(v, f, cams)[(v[:, 2] > -0.38) & (v[:, 2] < 0.15) & (np.linalg.norm(v[:, :2], axis=1) < 0.35)] < 0.3).all()
    v2, f2, removed, added = fill_unobserved(v, f, cams)
    assert removed == 0 and added == 0 and len(f2) == len(f)


def test_auto_fills_only_an_object_fit_against_its_masks(tmp_path):
    """make_mesh: auto replaces the bulge with masks and a constant background, not without masks,
    not with a background model; 'on' forces it."""
    import torch
    import stages.mesh as M
    orig = M.load_sdf
    M.load_sdf = lambda *a, **k: _vase
    out = {}
    try:
        for name, bg, with_masks, mode in (("masked", "constant", True, "auto"), ("bare", "constant", False, "auto"),
                                           ("nerf", "nerf", True, "auto"), ("forced", "constant", False, "on")):
            root = tmp_path / name
            (root / "model").mkdir(parents=True)
            torch.save({}, root / "model" / "w.pt")
            write_json(root / "model" / "index.json", {"schema": "sdf_model", "weights": "w.pt", "sdf_function": "w.pt",
                                                       "config": {"params": {"background": bg}},
                                                       "world_from_unit": np.eye(4).tolist()})
            cams = [Camera(c[0], 96, 96, K, c[2]) for c in _ring([15, 45])]
            write_camera_set(root / "cameras", cams, np.eye(4))
            masks = None
            if with_masks:
                masks = root / "masks"; masks.mkdir()
                for c in cams:
                    write_mask(masks / f"{c.id}.png", np.ones((96, 96), bool))
                write_json(masks / "index.json", {"schema": "mask_set", "foreground_value": 255, "masks": [
                    {"id": c.id, "file": f"{c.id}.png", "width": 96, "height": 96} for c in cams]})
            idx = make_mesh(root / "model", root / "cameras", masks, root / "m", root / "fg",
                            Params(resolution=96, coarse_resolution=16, chunk=6, fill_unobserved=mode))
            out[name] = (idx["extraction"]["unobserved_faces"], read_ply(root / "m" / "mesh.ply")[0][:, 2].min())
    finally:
        M.load_sdf = orig
    assert out["masked"][0] > 0 and out["masked"][1] > -0.36 and out["forced"][0] == out["masked"][0]
    assert out["bare"][0] == 0 and out["nerf"][0] == 0 and out["bare"][1] < -0.43
    assert read_index(tmp_path / "masked" / "m")["watertight"]


def test_bulges_tells_a_cap_from_a_cavity_and_a_bent_rim():
    """A cone under a flat rim, faces outward: a bulge. The same cone pushed up into the rim's
    inside (its faces still outward of the solid, so they face into the plane): a cavity. A saddle
    rim (off its plane by half its radius): no flat closure is a guess there."""
    from stages.mesh.cleanup import bulges
    t = np.linspace(0, 2 * np.pi, 24, endpoint=False)
    rim = np.stack([np.cos(t), np.sin(t), np.zeros_like(t)], 1)
    i = np.arange(24)
    on_rest = np.r_[np.ones(24, bool), False]
    cap = np.stack([np.roll(i, -1), i, np.full(24, 24)], 1)         # outward (down) for an apex below
    down = np.concatenate([rim, [[0, 0, -0.5]]])
    assert bulges(down, cap, on_rest)
    up = np.concatenate([rim, [[0, 0, 0.5]]])                       # same winding, apex above: faces point down, into the rim plane's inside
    assert not bulges(up, cap, on_rest)
    saddle = down.copy(); saddle[:24, 2] = 0.5 * np.cos(2 * t)
    assert not bulges(saddle, cap, on_rest)
    assert not bulges(down, cap, np.zeros(25, bool))               # no rim: a closed part
