"""Mesh cleanup (pymeshlab, headless), DTU-style mask culling, stats, and normal-shaded figures."""
from __future__ import annotations

from pathlib import Path

import numpy as np


def cleanup(v: np.ndarray, f: np.ndarray, keep_largest: bool = False, min_component_diameter: float = 0.0,
            close_holes: int = 0, target_faces: int = 0, taubin_steps: int = 0) -> tuple[np.ndarray, np.ndarray]:
    """v [V, 3], f [F, 3] -> cleaned (v, f). min_component_diameter: share (0..1) of the bbox diagonal."""
    import pymeshlab
    if len(f) == 0:
        return v, f
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(v, np.float64), face_matrix=np.asarray(f, np.int32)))
    ms.meshing_remove_duplicate_vertices()
    ms.meshing_remove_duplicate_faces()
    if keep_largest:
        v2, f2 = ms.current_mesh().vertex_matrix(), ms.current_mesh().face_matrix()
        v2, f2 = largest_component(v2, f2)
        ms = pymeshlab.MeshSet()
        ms.add_mesh(pymeshlab.Mesh(vertex_matrix=v2, face_matrix=f2))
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
    m = ms.current_mesh()
    return m.vertex_matrix().copy(), m.face_matrix().astype(np.int64).copy()


def components(f: np.ndarray, nv: int) -> tuple[int, np.ndarray]:
    """Connected components over shared vertices -> (count, label per vertex [V])."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    if len(f) == 0:
        return 0, np.zeros(nv, np.int64)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    g = coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(nv, nv))
    n, lab = connected_components(g, directed=False)
    used = np.zeros(nv, bool); used[f.reshape(-1)] = True
    return int(len(np.unique(lab[used]))), lab


def largest_component(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Keep the component with the most faces."""
    _, lab = components(f, len(v))
    fl = lab[f[:, 0]]
    keep = fl == np.bincount(fl).argmax()
    return compact(v, f[keep])


def compact(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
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


def cull_by_masks(v: np.ndarray, f: np.ndarray, cams: list, masks: dict, dilate: int = 12) -> tuple[np.ndarray, np.ndarray, int]:
    """DTU/IDR-style culling: drop faces with a vertex that projects inside some view's image but
    outside its (dilated) foreground mask. cams: [(id, K [3,3], cam_from_unit [4,4], W, H)]; v unit frame."""
    import cv2
    bad = np.zeros(len(v), bool)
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
        out = np.zeros(len(v), bool)
        out[inside] = m[vi[inside], ui[inside]] == 0
        bad |= out
    keep = ~bad[f].any(1)
    n_removed = int((~keep).sum())
    v2, f2 = compact(v, f[keep]) if keep.any() else (v[:0], f[:0])
    return v2, f2, n_removed


def mesh_stats(v: np.ndarray, f: np.ndarray) -> dict:
    """vertices, faces, components, watertight (closed two-manifold), boundary edges, area."""
    import pymeshlab
    if len(f) == 0:
        return {"vertices": int(len(v)), "faces": 0, "components": 0, "watertight": False}
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(v, np.float64), face_matrix=np.asarray(f, np.int32)))
    t = ms.get_topological_measures()
    a = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    vol = float(np.einsum("ij,ij->i", v[f[:, 0]], np.cross(v[f[:, 1]], v[f[:, 2]])).sum() / 6)
    return {"vertices": int(len(v)), "faces": int(len(f)), "components": int(t["connected_components_number"]),
            "watertight": bool(t["boundary_edges"] == 0 and t["is_mesh_two_manifold"]),
            "boundary_edges": int(t["boundary_edges"]), "two_manifold": bool(t["is_mesh_two_manifold"]),
            "area": float(0.5 * np.linalg.norm(a, axis=1).sum()), "signed_volume": vol}


def vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    n = np.zeros_like(v)
    for i in range(3):
        np.add.at(n, f[:, i], fn)
    return n / (np.linalg.norm(n, axis=1, keepdims=True) + 1e-12)


def shade_normals_fallback(v: np.ndarray, f: np.ndarray, cam_from_world: np.ndarray, K: np.ndarray,
                           w: int, h: int) -> np.ndarray:
    """Minimal z-buffered triangle-centroid + vertex splat of camera-frame normals -> [h, w, 3] uint8."""
    n = vertex_normals(v, f)
    pts = np.concatenate([v, v[f].mean(1)])
    nrm = np.concatenate([n, n[f].mean(1)])
    pc = pts @ cam_from_world[:3, :3].T + cam_from_world[:3, 3]
    nc = nrm @ cam_from_world[:3, :3].T
    z = pc[:, 2]
    ok = z > 1e-6
    uv = (pc[ok] @ K.T)[:, :2] / z[ok, None]
    ui, vi = np.floor(uv[:, 0]).astype(int), np.floor(uv[:, 1]).astype(int)
    ins = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    ui, vi, zz, cc = ui[ins], vi[ins], z[ok][ins], nc[ok][ins]
    order = np.argsort(-zz)                       # far first, near overwrite
    img = np.full((h, w, 3), 255, np.uint8)
    col = np.clip((0.5 - 0.5 * cc) * 255, 0, 255).astype(np.uint8)   # OpenCV camera: towards viewer = -z
    img[vi[order], ui[order]] = col[order]
    return img


def normal_figures(v_world: np.ndarray, f: np.ndarray, cams: list, out: Path, n_views: int = 3) -> list[dict]:
    """Normal-shaded renders from a few input cameras. Uses stages.common.render.render_normals when it
    exists (signature probed), else the splat fallback above. cams: [(id, K, cam_from_world, W, H)]."""
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    if len(f) == 0 or not cams:
        return []
    pick = [cams[i] for i in np.linspace(0, len(cams) - 1, min(n_views, len(cams))).astype(int)]
    ims, how = [], "splat fallback"
    try:
        from stages.common.render import render_normals  # written by another engineer
    except Exception:
        render_normals = None
    for cid, K, M, w, h in pick:
        im = None
        if render_normals is not None:
            try:
                im = np.asarray(render_normals(v_world, f, K, M, w, h))
                how = "stages.common.render.render_normals"
            except Exception:
                im = None
        if im is None:
            im = shade_normals_fallback(v_world, f, M, K, w, h)
        ims.append((cid, im))
    fig, axes = plt.subplots(1, len(ims), figsize=(4 * len(ims), 4), squeeze=False)
    for ax, (cid, im) in zip(axes[0], ims):
        ax.imshow(im); ax.set_title(cid, fontsize=9); ax.axis("off")
    fig.tight_layout(); fig.savefig(out / "mesh_normals.png", dpi=90); plt.close(fig)
    return [{"file": "mesh_normals.png", "title": "Mesh normals",
             "caption": f"Normal-shaded mesh seen from {len(ims)} input cameras ({how})."}]
