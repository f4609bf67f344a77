"""Any triangle mesh as a built-in surface: ray-cast exactly with Open3D's ``RaycastingScene``.

The mesh is moved into the renderer's world: its ``up`` axis (x, y, z, -x, -y, -z of the file) to
+z, its bounding-box centre to the origin and its bounding radius (largest vertex distance from
that centre) to ``MESH_RADIUS``; faces wound inwards (negative volume) are flipped. Depth is the
exact ray-triangle distance (float32); normals are the interpolated area-weighted vertex normals
at the closest point (smooth shading, also across creases); albedo is the mesh's own
texture (OBJ ``vt`` + the material's ``map_Kd``) when it has one, else six photo tiles projected
along the axes and blended by the normal (texture.hexaplanar_albedo). f and sdf are Open3D's
signed distance (sign by ray parity, so only meaningful for closed meshes).
"""
from __future__ import annotations

import numpy as np
import torch

from stages.common.render import vertex_normals

from .meshfile import MeshFile
from .texture import albedo_from_srgb8, bilinear, hexaplanar_albedo, hexaplanar_tiles

MESH_RADIUS = 0.95
UP_AXES = {"z": np.eye(3), "y": np.array([[1, 0, 0], [0, 0, -1], [0, 1, 0]]),
           "x": np.array([[0, 0, -1], [0, 1, 0], [1, 0, 0]]), "-z": np.diag([1, -1, -1]),
           "-y": np.array([[1, 0, 0], [0, 0, 1], [0, -1, 0]]), "-x": np.array([[0, 0, 1], [0, 1, 0], [-1, 0, 0]])}


def world_from_file(vertices: np.ndarray, up: str) -> np.ndarray:
    """4x4 similarity taking the file's vertices [V, 3] to the renderer's world (see module doc)."""
    R = UP_AXES[up].astype(np.float64)
    v = vertices @ R.T
    c = (v.min(0) + v.max(0)) / 2
    s = MESH_RADIUS / max(float(np.linalg.norm(v - c, axis=1).max()), 1e-12)
    M = np.eye(4)
    M[:3, :3] = s * R
    M[:3, 3] = -s * c
    return M


class MeshField:
    """A triangle mesh (``MeshFile`` with faces) as a ``SurfaceField``."""

    def __init__(self, mesh: MeshFile, up: str = "y", name: str = "mesh"):
        import open3d as o3d
        M = world_from_file(mesh.vertices, up)
        self.name = name
        self.V = mesh.vertices @ M[:3, :3].T + M[:3, 3]
        self.F = np.asarray(mesh.faces, np.int64)
        V, F = self.V, self.F
        if np.einsum("ij,ij->i", V[F[:, 0]], np.cross(V[F[:, 1]], V[F[:, 2]])).sum() < 0:
            self.F = F[:, ::-1].copy()              # wound inwards: flip, so normals point outwards
        self.vn = torch.from_numpy(vertex_normals(self.V, self.F))
        self.uv = None if mesh.texture is None else torch.from_numpy(mesh.texcoords)
        self.ftex = None if mesh.texture is None else torch.from_numpy(mesh.face_texcoords)
        self.texture_file = mesh.texture
        self._F = torch.from_numpy(self.F)
        self.scene = o3d.t.geometry.RaycastingScene()
        self.scene.add_triangles(o3d.core.Tensor(self.V.astype(np.float32)), o3d.core.Tensor(self.F.astype(np.uint32)))
        self.bound = float(np.linalg.norm(self.V, axis=1).max()) * 1.01 + 1e-3
        self._o3d = o3d

    def trace(self, O: torch.Tensor, D: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(t [M], hit [M], uv [M, 3] = (triangle id, barycentrics b1, b2) with
        P = (1 - b1 - b2) v0 + b1 v1 + b2 v2)."""
        rays = self._o3d.core.Tensor(torch.cat([O, D], 1).float().numpy())
        r = self.scene.cast_rays(rays)
        th = torch.from_numpy(r["t_hit"].numpy())
        hit = torch.isfinite(th)
        t = torch.where(hit, th, torch.zeros_like(th)).to(O.dtype)
        uv = torch.cat([torch.from_numpy(r["primitive_ids"].numpy().astype(np.float64))[:, None],
                        torch.from_numpy(r["primitive_uvs"].numpy().astype(np.float64))], 1)
        return t, hit, uv

    def _interpolate(self, attr: torch.Tensor, faces: torch.Tensor, uv: torch.Tensor) -> torch.Tensor:
        """Barycentric interpolation of per-vertex ``attr`` [N, C] over faces [F, 3] at uv [M, 3]."""
        tri = faces[uv[:, 0].long()]
        b1, b2 = uv[:, 1:2].to(attr.dtype), uv[:, 2:3].to(attr.dtype)
        return (1 - b1 - b2) * attr[tri[:, 0]] + b1 * attr[tri[:, 1]] + b2 * attr[tri[:, 2]]

    def normal(self, P: torch.Tensor) -> torch.Tensor:
        c = self.scene.compute_closest_points(self._o3d.core.Tensor(P.float().numpy()))
        uv = torch.cat([torch.from_numpy(c["primitive_ids"].numpy().astype(np.float64))[:, None],
                        torch.from_numpy(c["primitive_uvs"].numpy().astype(np.float64))], 1)
        n = self._interpolate(self.vn, self._F, uv)
        return (n / torch.clamp(n.norm(dim=1, keepdim=True), min=1e-12)).to(torch.float32)

    def texture(self, resolution: int) -> torch.Tensor:
        """The mesh's own texture (linear albedo), or six photo tiles (~1.3 texels per pixel)."""
        if self.texture_file is not None:
            import cv2
            img = cv2.imread(str(self.texture_file), cv2.IMREAD_COLOR)
            if img is None:
                raise ValueError(f"{self.texture_file}: the mesh's texture cannot be read")
            return torch.from_numpy(albedo_from_srgb8(cv2.cvtColor(img, cv2.COLOR_BGR2RGB)))
        return torch.from_numpy(hexaplanar_tiles(self.name, int(np.clip(1.3 * resolution, 256, 1024))))

    def albedo(self, tex: torch.Tensor, uv: torch.Tensor, P: torch.Tensor, n: torch.Tensor) -> torch.Tensor:
        if self.texture_file is None:
            return hexaplanar_albedo(tex, P, n, self.bound)
        tc = self._interpolate(self.uv, self.ftex, uv)
        th, tw = tex.shape[:2]
        return bilinear(tex, (tc[:, 0] * tw - 0.5).to(tex.dtype), ((1 - tc[:, 1]) * th - 0.5).to(tex.dtype))

    def mesh(self) -> tuple[np.ndarray, np.ndarray]:
        return self.V.copy(), self.F.copy()

    def f_np(self, pts: np.ndarray) -> np.ndarray:
        q = self._o3d.core.Tensor(np.asarray(pts, np.float32))
        return self.scene.compute_signed_distance(q).numpy().astype(np.float64)

    def sdf_np(self, pts: np.ndarray) -> np.ndarray:
        return self.f_np(pts)
