"""Mesh cleanup (pymeshlab, headless), DTU-style mask culling, visibility culling, stats, and normal-shaded figures."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.common.meshlab import arrays, meshset
from stages.common.render import rasterize, render_normals, vertex_normals


def cleanup(v: np.ndarray, f: np.ndarray, keep_largest: bool = False, min_component_diameter: float = 0.0,
            close_holes: int = 0, target_faces: int = 0, taubin_steps: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """v [V, 3], f [F, 3] -> cleaned (v, f). min_component_diameter: share (0..1) of the bbox diagonal;
    keep_largest keeps the connected component with the most faces (ties: all of the largest)."""
    import pymeshlab
    if len(f) == 0:
        return v, f
    ms = meshset(v, f)
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_duplicate_faces()
    if keep_largest:
        ms.compute_selection_by_small_disconnected_components_per_face(nbfaceratio=1.0)
        ms.meshing_remove_selected_vertices_and_faces()
    elif min_component_diameter > 0:
        ms.meshing_remove_connected_component_by_diameter(
            mincomponentdiag=pymeshlab.PercentageValue(100.0 * min_component_diameter), removeunref=True)
    if close_holes > 0:
        try:
            ms.meshing_close_holes(maxholesize=int(close_holes), selfintersection=False)
        except Exception:  # pymeshlab refuses on non-manifold input; leave the holes
            pass
    if target_faces > 0 and ms.current_mesh().face_number() > target_faces:
        ms.meshing_decimation_quadric_edge_collapse(targetfacenum=int(target_faces), preservenormal=True,
                                                    preservetopology=True, optimalplacement=True)
    if taubin_steps > 0:
        ms.apply_coord_taubin_smoothing(stepsmoothnum=int(taubin_steps))
    ms.meshing_remove_unreferenced_vertices()
    return arrays(ms)


def compact(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Drop vertices no face uses (and renumber the faces)."""
    used = np.unique(f.reshape(-1))
    remap = -np.ones(len(v), np.int64); remap[used] = np.arange(len(used))
    return v[used], remap[f]


def drop_bound_cap(v: np.ndarray, f: np.ndarray, bound: float, cell: float) -> tuple[np.ndarray, np.ndarray, int]:
    """Remove the faces max(f, |x| - bound) creates on the sphere: every vertex within one cell
    of |x| = bound (the cap a clipped open surface gets). v [N, 3] unit frame; cell: MC cell edge."""
    on = np.linalg.norm(v, axis=1) >= bound - cell
    cap = on[f].all(1)
    n = int(cap.sum())
    if not n:
        return v, f, 0
    v2, f2 = compact(v, f[~cap]) if (~cap).any() else (v[:0], f[:0])
    return v2, f2, n


def cull_by_masks(v: np.ndarray, f: np.ndarray, cams: list, masks: dict, dilate: int = 12, min_views: int = 1,
                  keep: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, int]:
    """Silhouette culling: drop faces with a vertex that projects inside the image but outside the
    (dilated) foreground mask of at least ``min_views`` views. min_views 1 with a dilation is the
    DTU/IDR rule; a vote of several views with no dilation drops the surface the silhouettes rule
    out (webs across gaps, the fattened side of thin parts) while a thin part that some views' masks
    lose survives. keep [F] bool: faces that stay whatever the vote. cams: [(id, K [3,3], cam_from_unit [4,4],
    W, H)]; v unit frame."""
    import cv2
    votes = np.zeros(len(v), np.int32)
    k = np.ones((2 * dilate + 1, 2 * dilate + 1), np.uint8) if dilate > 0 else None
    for cid, K, M, w, h in cams:
        if cid not in masks:
            continue
        m = (masks[cid] > 127).astype(np.uint8)
        if m.shape != (h, w):
            m = cv2.resize(m, (w, h), interpolation=cv2.INTER_NEAREST)
        if k is not None:
            m = cv2.dilate(m, k)
        pc = v @ M[:3, :3].T + M[:3, 3]
        z = pc[:, 2]
        uv = (pc @ K.T)[:, :2] / np.where(np.abs(z) < 1e-9, 1e-9, z)[:, None]
        ui, vi = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
        inside = (z > 0) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
        votes[np.flatnonzero(inside)[m[vi[inside], ui[inside]] == 0]] += 1
    bad = votes >= max(min_views, 1)
    keep = ~bad[f].any(1) if keep is None else keep | ~bad[f].any(1)
    n_removed = int((~keep).sum())
    v2, f2 = compact(v, f[keep]) if keep.any() else (v[:0], f[:0])
    return v2, f2, n_removed


def visible_vertices(v: np.ndarray, f: np.ndarray, K: np.ndarray, M: np.ndarray, w: int, h: int,
                     depth_tol: float = 0.01) -> np.ndarray:
    """[V] bool: the vertices one camera sees, i.e. that project into its image no deeper than the mesh's
    own rendered depth there x (1 + depth_tol). K [3, 3]; M [4, 4] cam_from_(mesh frame)."""
    zbuf = rasterize(v, f, K, M, w, h)[2]
    pc = v @ M[:3, :3].T + M[:3, 3]
    z = pc[:, 2]
    uv = (pc @ K.T)[:, :2] / np.where(z > 1e-9, z, 1.0)[:, None]
    ui, vi = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
    inside = (z > 1e-9) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    ok = np.zeros(len(v), bool)
    ok[inside] = z[inside] <= zbuf[vi[inside], ui[inside]] * (1.0 + depth_tol)
    return ok


def cull_unseen(v: np.ndarray, f: np.ndarray, cams: list, depth_tol: float = 0.01) -> tuple[np.ndarray, np.ndarray, int]:
    """Visibility culling (as MonoSDF's and Neuralangelo's scripts do for scenes without masks): render
    the mesh's depth into every camera and keep the faces with a vertex that some view sees
    (``visible_vertices``). What no camera sees (the closure behind walls, under a table, inside the
    ground) is not a reconstruction. cams: [(id, K [3,3], cam_from_unit [4,4], W, H)]; v [N, 3] unit frame."""
    seen = np.zeros(len(v), bool)
    for _, K, M, w, h in cams:
        seen |= visible_vertices(v, f, K, M, w, h, depth_tol)
    keep = seen[f].any(1)
    n_removed = int((~keep).sum())
    v2, f2 = compact(v, f[keep]) if keep.any() else (v[:0], f[:0])
    return v2, f2, n_removed


def observation_cosine(v: np.ndarray, f: np.ndarray, cams: list, depth_tol: float = 0.01) -> np.ndarray:
    """[V] per vertex the best cosine between its outward normal and the direction to a camera that sees
    it (``visible_vertices``); -1 where no camera does. cams: [(id, K, cam_from_(mesh frame), W, H)]."""
    n = vertex_normals(v, f)
    best = np.full(len(v), -1.0)
    for _, K, M, w, h in cams:
        vis = visible_vertices(v, f, K, M, w, h, depth_tol)
        d = (-M[:3, :3].T @ M[:3, 3]) - v
        cos = np.einsum("ij,ij->i", d, n) / (np.linalg.norm(d, axis=1) + 1e-30)
        best = np.where(vis, np.maximum(best, cos), best)
    return best


def fill_unobserved(v: np.ndarray, f: np.ndarray, cams: list, cos_min: float = 0.3, min_share: float = 0.002
                    ) -> tuple[np.ndarray, np.ndarray, int, int]:
    """Replace the surface that no camera observes by a flat closure over its rim. A vertex is
    observed when some camera sees it at cos(normal, view) >= cos_min (``observation_cosine``); the
    connected regions of faces with no observed vertex whose area is at least ``min_share`` of the
    mesh's and that bulge out of the plane of their rim (``bulges``: not cavities, not closed parts)
    are removed, and each hole they leave (only those) is closed by a fan from its rim's centroid
    (flat over a flat rim). This is the closure of a bottom no camera saw, which the fit draws down
    to the lowest point the visual hull allows; the flat closure is what an object standing on a
    table has there.
    v [V, 3], f [F, 3] (closed, outward wound); cams: [(id, K, cam_from_(mesh frame), W, H)].
    -> (v, f, faces removed, faces added); the added faces are f's last rows."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    if len(f) == 0:
        return v, f, 0, 0
    bad = np.flatnonzero((observation_cosine(v, f, cams) < cos_min)[f].all(1))
    if not len(bad):
        return v, f, 0, 0
    area = 0.5 * np.linalg.norm(np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]]), axis=1)
    inc = coo_matrix((np.ones(3 * len(bad)), (np.repeat(np.arange(len(bad)), 3), f[bad].reshape(-1))),
                     shape=(len(bad), len(v))).tocsr()
    n, label = connected_components(inc @ inc.T, directed=False)     # faces joined through a shared vertex
    big = np.flatnonzero(np.bincount(label, area[bad], n) >= min_share * area.sum())
    others = np.ones(len(f), bool)
    others[bad] = False
    on_rest = np.zeros(len(v), bool)
    on_rest[f[others].reshape(-1)] = True
    drop = np.zeros(len(f), bool)
    for k in big:
        faces = bad[label == k]
        if bulges(v, f[faces], on_rest):
            drop[faces] = True
    if not drop.any():
        return v, f, 0, 0
    rim = np.zeros(len(v), bool)
    rim[f[drop].reshape(-1)] = True
    v2, f2 = compact(v, f[~drop])
    rim = rim[np.unique(f[~drop].reshape(-1))]
    loops = [lp for lp in boundary_loops(f2) if rim[lp].all()]          # the holes the cut left, only
    if not loops:
        return v, f, 0, 0
    centres = np.array([v2[lp].mean(0) for lp in loops])
    fan = [np.stack([np.roll(lp, -1), lp, np.full(len(lp), len(v2) + i)], 1) for i, lp in enumerate(loops)]
    fill = np.concatenate(fan)
    return np.concatenate([v2, centres]), np.concatenate([f2, fill]), int(drop.sum()), int(len(fill))


def bulges(v: np.ndarray, region: np.ndarray, on_rest: np.ndarray, min_outward: float = 0.0,
           max_rim_bend: float = 0.25) -> bool:
    """Is a region (faces region [R, 3] of v) a bulge over the plane of a flat rim (its vertices that
    the rest of the mesh uses, on_rest [V] bool)? Its outward normal must point away from the rest, as
    a closure of an unseen bottom's does, not into a cavity (the underside of a chair's seat):
    min_outward bounds the area-weighted mean of the faces' normal along the rim plane's normal
    (oriented from the rim towards the region). The rim must be flat enough for a flat closure to be
    a guess at all: RMS distance off its plane <= max_rim_bend x its RMS radius in the plane. A closed
    region (no rim) is no bulge."""
    rv = np.unique(region.reshape(-1))
    rim = rv[on_rest[rv]]
    if len(rim) < 3:
        return False
    c = v[rim].mean(0)
    _, sv, vt = np.linalg.svd(v[rim] - c, full_matrices=False)
    if sv[2] > max_rim_bend * np.hypot(sv[0], sv[1]):
        return False
    n = vt[2] if ((v[rv] - c) @ vt[2]).mean() >= 0 else -vt[2]
    fn = np.cross(v[region[:, 1]] - v[region[:, 0]], v[region[:, 2]] - v[region[:, 0]])
    return float((fn @ n).sum() / (np.linalg.norm(fn, axis=1).sum() + 1e-30)) >= min_outward


def boundary_loops(f: np.ndarray) -> list[np.ndarray]:
    """The closed loops of boundary edges of a triangle mesh f [F, 3], each a vertex index array in
    the faces' winding (edge a -> b of a face with no face holding b -> a), each simple (a walk through
    a vertex where loops touch is split there), so every boundary edge lands in exactly one loop."""
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    key = e[:, 0] * (f.max() + 1) + e[:, 1]
    rev = e[:, 1] * (f.max() + 1) + e[:, 0]
    b = e[~np.isin(key, rev)]
    nxt: dict[int, list[int]] = {}
    for a, c in b:
        nxt.setdefault(int(a), []).append(int(c))
    loops = []
    for a0 in list(nxt):
        while nxt.get(a0):
            lp, a = [a0], nxt[a0].pop()
            while a != a0 and nxt.get(a):
                lp.append(a)
                a = nxt[a].pop()
            if a == a0:
                loops += [lp for lp in simple_cycles(lp) if len(lp) >= 3]
    return loops


def simple_cycles(walk: list[int]) -> list[np.ndarray]:
    """A closed walk of vertex ids (first vertex not repeated at the end) split into simple cycles
    where it passes a vertex twice (a rim pinched at one vertex: two loops, each fanned on its own)."""
    out, stack, at = [], [], {}
    for a in walk:
        if a in at:
            i = at[a]
            out.append(np.array(stack[i:], np.int64))
            for b in stack[i + 1:]:
                del at[b]
            del stack[i + 1:]
        else:
            at[a] = len(stack)
            stack.append(a)
    out.append(np.array(stack, np.int64))
    return out


def mesh_stats(v: np.ndarray, f: np.ndarray) -> dict:
    """vertices, faces, components, watertight (closed two-manifold), boundary edges, area."""
    if len(f) == 0:
        return {"vertices": int(len(v)), "faces": 0, "components": 0, "watertight": False}
    t = meshset(v, f).get_topological_measures()
    a = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vol = float(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6)
    return {"vertices": int(len(v)), "faces": int(len(f)), "components": int(t["connected_components_number"]),
            "watertight": bool(t["boundary_edges"] == 0 and t["is_mesh_two_manifold"]),
            "boundary_edges": int(t["boundary_edges"]), "two_manifold": bool(t["is_mesh_two_manifold"]),
            "area": float(0.5 * np.linalg.norm(a, axis=1).sum()), "signed_volume": vol}


def normal_figures(v_world: np.ndarray, f: np.ndarray, cams: list, out: Path, n_views: int = 3) -> list[dict]:
    """Normal-shaded renders (``stages.common.render.render_normals``) from a few input cameras.
    cams: [(id, K, cam_from_world, W, H)]."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    if len(f) == 0 or not cams:
        return []
    pick = [cams[i] for i in np.linspace(0, len(cams) - 1, min(n_views, len(cams))).astype(int)]
    ims = [(cid, render_normals(v_world, f, K, M, w, h)) for cid, K, M, w, h in pick]
    fig, axes = plt.subplots(1, len(ims), figsize=(4 * len(ims), 4), squeeze=False)
    for ax, (cid, im) in zip(axes[0], ims):
        ax.imshow(im); ax.set_title(cid, fontsize=9); ax.axis("off")
    fig.tight_layout(); fig.savefig(out / "mesh_normals.png", dpi=90); plt.close(fig)
    return [{"file": "mesh_normals.png", "title": "Mesh normals",
             "caption": f"Normal-shaded mesh seen from {len(ims)} input cameras."}]
