"""Mesh cleanup (pymeshlab, headless), DTU-style mask culling, visibility culling, stats, and normal-shaded figures."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from stages.common.meshlab import arrays, meshset
from stages.common.render import rasterize, render_normals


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


def cull_by_masks(v: np.ndarray, f: np.ndarray, cams: list, masks: dict, dilate: int = 12, min_views: int = 1
                  ) -> tuple[np.ndarray, np.ndarray, int]:
    """Silhouette culling: drop faces with a vertex that projects inside the image but outside the
    (dilated) foreground mask of at least ``min_views`` views. min_views 1 with a dilation is the
    DTU/IDR rule; a vote of several views with no dilation drops the surface the silhouettes rule
    out (webs across gaps, the fattened side of thin parts) while a thin part that some views' masks
    lose survives. cams: [(id, K [3,3], cam_from_unit [4,4], W, H)]; v unit frame."""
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
    keep = ~bad[f].any(1)
    n_removed = int((~keep).sum())
    v2, f2 = compact(v, f[keep]) if keep.any() else (v[:0], f[:0])
    return v2, f2, n_removed


def cull_unseen(v: np.ndarray, f: np.ndarray, cams: list, depth_tol: float = 0.01) -> tuple[np.ndarray, np.ndarray, int]:
    """Visibility culling (as MonoSDF's and Neuralangelo's scripts do for scenes without masks): render
    the mesh's depth into every camera and keep the faces with a vertex that some view sees, i.e. that
    projects into its image no deeper than the rendered depth there x (1 + depth_tol). What no camera
    sees (the closure behind walls, under a table, inside the ground) is not a reconstruction.
    cams: [(id, K [3,3], cam_from_unit [4,4], W, H)]; v [N, 3] unit frame."""
    seen = np.zeros(len(v), bool)
    for _, K, M, w, h in cams:
        zbuf = rasterize(v, f, K, M, w, h)[2]
        pc = v @ M[:3, :3].T + M[:3, 3]
        z = pc[:, 2]
        uv = (pc @ K.T)[:, :2] / np.where(z > 1e-9, z, 1.0)[:, None]
        ui, vi = np.floor(uv[:, 0]).astype(np.int64), np.floor(uv[:, 1]).astype(np.int64)
        inside = (z > 1e-9) & (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
        ok = np.zeros(len(v), bool)
        ok[inside] = z[inside] <= zbuf[vi[inside], ui[inside]] * (1.0 + depth_tol)
        seen |= ok
    keep = seen[f].any(1)
    n_removed = int((~keep).sum())
    v2, f2 = compact(v, f[keep]) if keep.any() else (v[:0], f[:0])
    return v2, f2, n_removed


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
