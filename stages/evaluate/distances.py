"""Surface sampling (area-uniform, DTU radius thinning, voxel downsampling) and exact
point-to-triangle-mesh distances.

Distances are to the nearest point of the other mesh's triangles, never to its nearest sample (a
nearest-sample distance has a floor of ~0.2-0.35% of the radius even for a perfect mesh). The bulk
queries use vcglib's uniform-grid closest-face search through pymeshlab (C++; ~1.6 s per 100k
near-surface points on a shared 2-core machine), bounded by a search radius ``cap`` so that far
outliers stay cheap; ``closest_point_on_triangles`` (Ericson's region test, vectorised numpy) is
the independent brute-force reference the tests check it against.
"""
from __future__ import annotations

import numpy as np
from scipy.spatial import cKDTree


def closest_point_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> np.ndarray:
    """Closest points [M, 3] on triangles (a, b, c) [M, 3] to points p [M, 3] (Ericson, RTCD 5.1.5),
    vectorised over the seven Voronoi regions; degenerate triangles fall back to their edges."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = (ab * ap).sum(1), (ac * ap).sum(1)
    bp = p - b
    d3, d4 = (ab * bp).sum(1), (ac * bp).sum(1)
    cp = p - c
    d5, d6 = (ab * cp).sum(1), (ac * cp).sum(1)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    tiny = 1e-300
    # interior (face region) by default
    den = va + vb + vc
    den = np.where(np.abs(den) < tiny, tiny, den)
    v = vb / den
    w = vc / den
    out = a + ab * v[:, None] + ac * w[:, None]
    done = np.zeros(len(p), dtype=bool)

    def put(mask: np.ndarray, val: np.ndarray) -> None:
        nonlocal done
        m = mask & ~done
        out[m] = val[m]
        done |= m

    # vertex regions
    put((d1 <= 0) & (d2 <= 0), a)
    put((d3 >= 0) & (d4 <= d3), b)
    put((d6 >= 0) & (d5 <= d6), c)
    # edge regions
    t = d1 / np.where(np.abs(d1 - d3) < tiny, tiny, d1 - d3)
    put((vc <= 0) & (d1 >= 0) & (d3 <= 0), a + ab * t[:, None])
    t = d2 / np.where(np.abs(d2 - d6) < tiny, tiny, d2 - d6)
    put((vb <= 0) & (d2 >= 0) & (d6 <= 0), a + ac * t[:, None])
    e1, e2 = d4 - d3, d5 - d6
    t = e1 / np.where(np.abs(e1 + e2) < tiny, tiny, e1 + e2)
    put((va <= 0) & (e1 >= 0) & (e2 >= 0), b + (c - b) * t[:, None])
    # degenerate (zero-area) triangles that reached the face branch: best of the three edges
    degen = ~done & (np.abs(va + vb + vc) <= 1e-14 * ((ab * ab).sum(1) * (ac * ac).sum(1) + tiny))
    if degen.any():
        best = None
        for s, e in ((a, b), (b, c), (c, a)):
            se = e[degen] - s[degen]
            tt = np.clip(((p[degen] - s[degen]) * se).sum(1) / np.maximum((se * se).sum(1), tiny), 0, 1)
            q = s[degen] + se * tt[:, None]
            dq = ((p[degen] - q) ** 2).sum(1)
            if best is None:
                best, bd = q, dq
            else:
                sel = dq < bd
                best[sel], bd[sel] = q[sel], dq[sel]
        out[degen] = best
    return out


def brute_force_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Exact distance [N] from every point to every triangle, O(N F): the reference for tests."""
    p = np.asarray(points, dtype=np.float64)
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces, dtype=np.int64)]
    best = np.full(len(p), np.inf)
    for t in tri:
        q = closest_point_on_triangles(p, *(np.broadcast_to(t[i], p.shape) for i in range(3)))
        best = np.minimum(best, np.linalg.norm(p - q, axis=1))
    return best


def _meshset(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray):
    import pymeshlab
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(vertices, dtype=np.float64),
                               face_matrix=np.asarray(faces, dtype=np.int32)))
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(points, dtype=np.float64).reshape(-1, 3)))
    return ms, pymeshlab


def mesh_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, cap: float) -> np.ndarray:
    """Exact unsigned distance [N] from points to the nearest point of the mesh's triangles, by
    vcglib's uniform-grid search (pymeshlab; float32 result, relative precision ~1e-7); ``inf``
    where it exceeds ``cap`` (the search radius, which keeps far points cheap)."""
    if len(points) == 0:
        return np.zeros(0)
    ms, pml = _meshset(points, vertices, faces)
    ms.apply_filter("compute_scalar_by_distance_from_another_mesh_per_vertex", measuremesh=1, refmesh=0,
                    signeddist=False, maxdist=pml.PureValue(float(cap)))
    d = np.asarray(ms.mesh(1).vertex_scalar_array(), dtype=np.float64).copy()
    d[d > cap] = np.inf                                   # vcglib reports 2*cap when nothing is found
    return d


def closest_points(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray,
                   cap: float) -> tuple[np.ndarray, np.ndarray]:
    """(closest point on the mesh [N, 3], distance [N]; inf beyond ``cap``), via vcglib's vertex
    attribute transfer with geometry transfer (it moves each point onto its closest surface point)."""
    d = mesh_distance(points, vertices, faces, cap)
    ms, pml = _meshset(points, vertices, faces)
    ms.apply_filter("transfer_attributes_per_vertex", sourcemesh=0, targetmesh=1, geomtransfer=True,
                    colortransfer=False, qualitytransfer=False, upperbound=pml.PureValue(float(cap)))
    q = np.asarray(ms.mesh(1).vertex_matrix(), dtype=np.float64).copy()
    return q, d


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """n area-uniform random points on the mesh -> (points [n, 3], face index [n])."""
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    tri = v[f]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    face_idx = rng.choice(len(f), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    a, b, c = tri[face_idx, 0], tri[face_idx, 1], tri[face_idx, 2]
    pts = a * (1 - s)[:, None] + b * (s * (1 - r2))[:, None] + c * (s * r2)[:, None]
    return pts, face_idx


def mesh_area(vertices: np.ndarray, faces: np.ndarray) -> float:
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces, dtype=np.int64)]
    return float(0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1).sum())


def radius_thin(points: np.ndarray, r: float, rng: np.random.Generator) -> np.ndarray:
    """DTU's random-order downsampling: visit points in random order, keep one and drop every
    unvisited point within r of it. Computed as the lexicographically-first maximal independent set
    of the r-neighbour graph under the random order (same answer as the sequential loop), in
    vectorised rounds. Returns the kept indices (sorted)."""
    n = len(points)
    if n == 0:
        return np.zeros(0, dtype=np.int64)
    prio = rng.permutation(n)
    pairs = cKDTree(points).query_pairs(r, output_type="ndarray")
    if len(pairs) == 0:
        return np.arange(n)
    i, j = pairs[:, 0], pairs[:, 1]
    state = np.zeros(n, dtype=np.int8)                  # 0 undecided, 1 kept, -1 dropped
    while True:
        live = (state[i] == 0) & (state[j] == 0)
        i, j = i[live], j[live]
        und = state == 0
        # a point whose undecided neighbours all have larger priority is kept
        has_smaller = np.zeros(n, dtype=bool)
        has_smaller[np.where(prio[i] < prio[j], j, i)] = True
        win = und & ~has_smaller
        state[win] = 1
        drop = np.zeros(n, dtype=bool)
        drop[j[win[i]]] = True
        drop[i[win[j]]] = True
        state[drop & (state == 0)] = -1
        if not (state == 0).any():
            break
    return np.nonzero(state == 1)[0]


def voxel_downsample(points: np.ndarray, voxel: float, rng: np.random.Generator) -> np.ndarray:
    """One random representative point per occupied voxel of size ``voxel`` (it stays on the surface,
    unlike a voxel mean). Returns indices."""
    if len(points) == 0:
        return np.zeros(0, dtype=np.int64)
    order = rng.permutation(len(points))
    keys = np.floor((points[order] - points.min(0)) / voxel).astype(np.int64)
    _, first = np.unique(keys, axis=0, return_index=True)
    return np.sort(order[first])
