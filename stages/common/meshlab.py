"""pymeshlab (headless) glue shared by the mesh stage and the marching-cubes extractor."""
from __future__ import annotations

import numpy as np


def meshset(v: np.ndarray, f: np.ndarray):
    """A pymeshlab MeshSet holding the triangle mesh (v [V, 3], f [F, 3])."""
    import pymeshlab
    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(vertex_matrix=np.asarray(v, np.float64), face_matrix=np.asarray(f, np.int32)))
    return ms


def arrays(ms) -> tuple[np.ndarray, np.ndarray]:
    """(vertices [V, 3] float64, faces [F, 3] int64) of the MeshSet's current mesh."""
    m = ms.current_mesh()
    return m.vertex_matrix().copy(), m.face_matrix().astype(np.int64).copy()


def weld(v: np.ndarray, f: np.ndarray, tol: float) -> tuple[np.ndarray, np.ndarray]:
    """Merge vertices closer than ``tol`` (vcglib's merge close vertices, which also drops the faces
    that become degenerate); the original vertex and face order is kept."""
    import pymeshlab
    if len(f) == 0:
        return v, f
    ms = meshset(v, f)
    ms.meshing_merge_close_vertices(threshold=pymeshlab.PureValue(float(tol)))
    return arrays(ms)
