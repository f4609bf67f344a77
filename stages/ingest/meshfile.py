"""Triangle meshes from a scene folder: Wavefront OBJ (with texture coordinates and the first
material's diffuse texture map) and PLY, checked, with one clear line naming the scene.yaml key."""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runner.context import StageInputError
from stages.common.io import read_ply


@dataclass(frozen=True)
class MeshFile:
    vertices: np.ndarray              # [V, 3] float64, the file's units and axes
    faces: np.ndarray | None          # [F, 3] int64 (None: a point cloud)
    texcoords: np.ndarray | None = None   # [T, 2] float64 OBJ vt (u right, v up, in [0, 1])
    face_texcoords: np.ndarray | None = None  # [F, 3] int64 indices into texcoords
    texture: Path | None = None       # the first material's map_Kd, when the file exists


def _index(tok: str, n: int) -> int:
    i = int(tok)
    return i - 1 if i > 0 else n + i


def read_obj(path: Path) -> MeshFile:
    """Vertices, fan-triangulated faces and (when every face has them) texture coordinates of an OBJ."""
    verts, uvs, faces, ftex, mtllibs = [], [], [], [], []
    with open(path, errors="replace") as fh:
        for line in fh:
            t = line.split()
            if not t:
                continue
            if t[0] == "v":
                verts.append([float(x) for x in t[1:4]])
            elif t[0] == "vt":
                uvs.append([float(x) for x in t[1:3]])
            elif t[0] == "f":
                parts = [x.split("/") for x in t[1:]]
                vi = [_index(p[0], len(verts)) for p in parts]
                ti = [_index(p[1], len(uvs)) if len(p) > 1 and p[1] else -1 for p in parts]
                for j in range(1, len(vi) - 1):
                    faces.append([vi[0], vi[j], vi[j + 1]])
                    ftex.append([ti[0], ti[j], ti[j + 1]])
            elif t[0] == "mtllib":
                mtllibs.append(line.split(None, 1)[1].strip())
    V = np.array(verts, float).reshape(-1, 3)
    F = np.array(faces, np.int64).reshape(-1, 3)
    FT = np.array(ftex, np.int64).reshape(-1, 3)
    if not uvs or len(FT) == 0 or (FT < 0).any() or FT.max() >= len(uvs):
        return MeshFile(V, F)
    return MeshFile(V, F, np.array(uvs, float).reshape(-1, 2), FT, _diffuse_map(path.parent, mtllibs))


def _diffuse_map(folder: Path, mtllibs: list[str]) -> Path | None:
    """The first ``map_Kd`` of the first readable material library, if its image exists."""
    for lib in mtllibs:
        p = folder / lib
        if not p.is_file():
            continue
        for line in p.read_text(errors="replace").splitlines():
            t = line.split(None, 1)
            if len(t) == 2 and t[0] == "map_Kd":
                tex = folder / t[1].strip().split()[-1]
                return tex if tex.is_file() else None
    return None


def load_mesh(path: Path, key: str) -> MeshFile:
    """Read and validate the mesh named by scene.yaml ``key`` (PLY or OBJ; a PLY point cloud with no
    faces is accepted, callers that need faces check)."""
    what = f"scene.yaml {key} {path.name}"
    if not path.is_file():
        raise StageInputError(f"{what}: file not found; put the mesh inside the scene folder")
    try:
        if path.suffix.lower() == ".obj":
            m = read_obj(path)
        elif path.suffix.lower() == ".ply":
            V, F, _ = read_ply(path)
            m = MeshFile(V, F if F is not None and len(F) else None)
        else:
            raise StageInputError(f"{what}: unsupported format {path.suffix!r}; use .ply or .obj")
    except (ValueError, IndexError, OSError) as e:
        raise StageInputError(f"{what}: cannot be read ({e}); export it as binary or ASCII PLY") from None
    V, F = m.vertices, m.faces
    if len(V) < 4 or not np.isfinite(V).all():
        raise StageInputError(f"{what}: needs at least 4 finite vertices (has {len(V)}); check the export")
    if F is not None and len(F) and (F.min() < 0 or F.max() >= len(V)):
        raise StageInputError(f"{what}: face indices out of range; re-export the mesh")
    if F is not None and not len(F):
        m = MeshFile(V, None)
    if m.texture is not None:
        import cv2
        if cv2.imread(str(m.texture), cv2.IMREAD_COLOR) is None:
            raise StageInputError(f"{what}: its texture {m.texture.name} cannot be read; save it as PNG or JPEG")
    return m
