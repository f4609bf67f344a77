"""Artifact I/O shared by stages: index JSON, 8-bit RGB PNG, single-channel masks, float32 EXR, PLY.

Every artifact is a folder holding an index file (``index.json`` unless the schema says otherwise)
plus the payload files it lists. Shapes: images [H, W, 3] uint8 RGB; masks [H, W] uint8;
depth / confidence [H, W] float32.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Mapping

import numpy as np

from runner.context import StageInputError
from runner.files import atomic_write
from runner.files import write_json as _write_json


# -- JSON ---------------------------------------------------------------------------------------
def write_json(path: Path, data: Any) -> None:
    """Write JSON atomically (temp file + rename), with sorted keys for stable digests."""
    _write_json(path, data, default=_json_default)


def _json_default(o: Any) -> Any:
    if isinstance(o, np.ndarray):
        return o.tolist()
    if isinstance(o, (np.floating, np.integer, np.bool_)):
        return o.item()
    if isinstance(o, Path):
        return str(o)
    raise TypeError(f"not JSON serialisable: {type(o).__name__}")


def read_json(path: Path) -> Any:
    with open(path) as f:
        return json.load(f)


def read_index(folder: Path, name: str = "index.json") -> dict:
    """Read an artifact's index file as it is (prefer the typed readers below)."""
    return read_json(Path(folder) / name)


# -- typed index readers: one per schema ----------------------------------------------------------
@dataclass(frozen=True)
class Entry:
    """One file an index lists: its id, file (relative to the artifact folder), size when the schema
    has one, and the entry as written (``fields``: per-view stats, detections, ...)."""
    id: str
    file: str
    width: int = 0
    height: int = 0
    fields: Mapping[str, Any] = field(default_factory=dict, repr=False)


def _index(folder: Path, schema: str, name: str = "index.json") -> dict:
    path = Path(folder) / name
    try:
        idx = read_json(path)
    except (OSError, ValueError) as e:
        raise StageInputError(f"{path}: {schema} index missing or unreadable ({e}); rerun the stage that "
                              "writes it") from None
    if not isinstance(idx, dict) or idx.get("schema", schema) != schema:
        raise StageInputError(f"{path}: not a {schema} index (schema {idx.get('schema') if isinstance(idx, dict) else idx!r})")
    return idx


def _entries(idx: dict, key: str, path: Path, file_key: str = "file") -> tuple[Entry, ...]:
    out = []
    for i, e in enumerate(idx.get(key) or []):
        if not isinstance(e, dict) or not isinstance(e.get("id"), str) or not isinstance(e.get(file_key), str):
            raise StageInputError(f"{path}: {key}[{i}]: needs a string 'id' and '{file_key}'")
        out.append(Entry(e["id"], e[file_key], int(e.get("width") or 0), int(e.get("height") or 0), e))
    return tuple(out)


@dataclass(frozen=True)
class ImageSet:
    """An image_set index: 8-bit RGB PNGs (``images``), optional per-image pinhole ``K``."""
    folder: Path
    images: tuple[Entry, ...]
    raw: Mapping[str, Any] = field(repr=False, default_factory=dict)

    @classmethod
    def read(cls, folder: Path) -> "ImageSet":
        idx = _index(folder, "image_set")
        return cls(Path(folder), _entries(idx, "images", Path(folder) / "index.json"), idx)

    def path(self, e: Entry) -> Path:
        return self.folder / e.file

    def by_id(self) -> dict[str, Entry]:
        return {e.id: e for e in self.images}


@dataclass(frozen=True)
class MaskSet:
    """A mask_set index: foreground masks (255 = object) and optional distractor masks (255 = distractor)."""
    folder: Path
    masks: tuple[Entry, ...]
    distractors: tuple[Entry, ...] = ()
    raw: Mapping[str, Any] = field(repr=False, default_factory=dict)

    @classmethod
    def read(cls, folder: Path) -> "MaskSet":
        idx, where = _index(folder, "mask_set"), Path(folder) / "index.json"
        return cls(Path(folder), _entries(idx, "masks", where), _entries(idx, "distractors", where), idx)

    def files(self, distractors: bool = False) -> dict[str, Path]:
        return {e.id: self.folder / e.file for e in (self.distractors if distractors else self.masks)}

    @property
    def outlines_object(self) -> bool:
        """Whether the foreground masks outline the object: the user's masks, a dark backdrop the masks
        stage found, or a mask_set that does not say. Where the stage found sky, a backdrop or nothing,
        the scene goes on beyond the object: only the distractor masks are to be trusted. A mask_set that
        says ``outlines_object`` (the masks stage: false for a dark backdrop too small to outline) is taken
        at its word."""
        if isinstance(self.raw.get("outlines_object"), bool):
            return self.raw["outlines_object"]
        return self.raw.get("background") in (None, "dark", "user")


@dataclass(frozen=True)
class DepthSet:
    """A depth_set index: per view a float32 z-depth EXR (``file``) and a confidence EXR."""
    folder: Path
    depths: tuple[Entry, ...]
    frame: str = "unit"
    raw: Mapping[str, Any] = field(repr=False, default_factory=dict)

    @classmethod
    def read(cls, folder: Path) -> "DepthSet":
        idx = _index(folder, "depth_set")
        return cls(Path(folder), _entries(idx, "depths", Path(folder) / "index.json", "depth"),
                   idx.get("frame", "unit"), idx)

    def depth_path(self, e: Entry) -> Path:
        return self.folder / e.file

    def confidence_path(self, e: Entry) -> Path | None:
        return self.folder / e.fields["confidence"] if e.fields.get("confidence") else None


@dataclass(frozen=True)
class GtIndex:
    """A gt index: whether GT exists, its mesh and cameras files, depth and mask files by view id,
    and the object's bounding radius and centre (GT world frame)."""
    folder: Path
    available: bool
    mesh: str | None = None
    cameras: str | None = None
    depths: Mapping[str, str] = field(default_factory=dict)
    masks: Mapping[str, str] = field(default_factory=dict)
    distractor_masks: Mapping[str, str] = field(default_factory=dict)
    """Synthetic clutter masks (255 = distractor) by view id; empty without distractors."""
    radius: float | None = None
    center: np.ndarray | None = None
    eval_sphere: tuple[np.ndarray, float] | None = None
    """(center, radius) the evaluator crops to when the GT mesh holds more than the object (index key
    ``eval_sphere``: {center, radius}), else None."""

    @classmethod
    def read(cls, folder: Path) -> "GtIndex":
        idx, where = _index(folder, "gt"), Path(folder) / "index.json"
        center, es = idx.get("center"), idx.get("eval_sphere")
        if es is not None and (not isinstance(es, Mapping) or "center" not in es or not es.get("radius")):
            raise StageInputError(f"{where}: eval_sphere must be {{center: [x, y, z], radius: r > 0}}, got {es!r}")
        return cls(Path(folder), bool(idx.get("available")), idx.get("mesh"), idx.get("cameras"),
                   {e.id: e.file for e in _entries(idx, "depths", where)},
                   {e.id: e.file for e in _entries(idx, "masks", where)},
                   {e.id: e.file for e in _entries(idx, "distractor_masks", where)},
                   float(idx["radius"]) if idx.get("radius") else None,
                   None if center is None else np.asarray(center, dtype=np.float64),
                   None if es is None else (np.asarray(es["center"], dtype=np.float64), float(es["radius"])))

    def path(self, rel: str) -> Path:
        return self.folder / rel


@dataclass(frozen=True)
class FileIndex:
    """An index naming one payload file: point_cloud (``frame`` world | unit), mesh, sdf_model
    (``file`` = weights; ``fields`` holds sdf_function, world_from_unit, heldout, config)."""
    folder: Path
    file: str
    frame: str = "world"
    fields: Mapping[str, Any] = field(repr=False, default_factory=dict)

    @classmethod
    def read(cls, folder: Path, schema: str, key: str = "file") -> "FileIndex":
        idx = _index(folder, schema)
        if not isinstance(idx.get(key), str):
            raise StageInputError(f"{Path(folder) / 'index.json'}: {schema} index names no {key!r} file; "
                                  "rerun the stage that writes it")
        return cls(Path(folder), idx[key], idx.get("frame", "world"), idx)

    @property
    def path(self) -> Path:
        return self.folder / self.file


@dataclass(frozen=True)
class WaveletFeatures:
    """A wavelet_features index: Z_wave per view (``features``: .npy [C, h, w], per-scale maps in the
    entry's ``scales``) and the ids the sdf stage should project (``selected``)."""
    folder: Path
    features: tuple[Entry, ...]
    selected: tuple[str, ...]
    raw: Mapping[str, Any] = field(repr=False, default_factory=dict)

    @classmethod
    def read(cls, folder: Path) -> "WaveletFeatures":
        idx = _index(folder, "wavelet_features")
        feats = _entries(idx, "features", Path(folder) / "index.json")
        return cls(Path(folder), feats, tuple(idx.get("selected") or [e.id for e in feats]), idx)


# -- images -------------------------------------------------------------------------------------
def write_rgb(path: Path, rgb: np.ndarray) -> None:
    """Write [H, W, 3] uint8 RGB as PNG."""
    import cv2
    assert rgb.ndim == 3 and rgb.shape[2] == 3 and rgb.dtype == np.uint8, (rgb.shape, rgb.dtype)
    if not cv2.imwrite(str(path), cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR)):
        raise OSError(f"could not write image {path}")


def read_rgb(path: Path) -> np.ndarray:
    """Read an 8-bit image as [H, W, 3] uint8 RGB."""
    import cv2
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise OSError(f"could not read image {path}")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)


def write_mask(path: Path, mask: np.ndarray) -> None:
    """Write a [H, W] mask (bool or uint8; foreground 255) as single-channel PNG."""
    import cv2
    m = mask.astype(np.uint8) * 255 if mask.dtype == bool else mask.astype(np.uint8)
    assert m.ndim == 2, m.shape
    if not cv2.imwrite(str(path), m):
        raise OSError(f"could not write mask {path}")


def read_mask(path: Path) -> np.ndarray:
    """Read a single-channel mask as [H, W] uint8."""
    import cv2
    m = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if m is None:
        raise OSError(f"could not read mask {path}")
    if m.ndim == 3:
        m = m[..., 0]
    return m


def read_image_set(folder: Path) -> tuple[dict, list[np.ndarray]]:
    """Index and all images of an image_set artifact."""
    s = ImageSet.read(folder)
    return dict(s.raw), [read_rgb(s.path(e)) for e in s.images]


def write_image_set(folder: Path, ids: list[str], images: list[np.ndarray], extra: dict | None = None) -> dict:
    """Write images as ``<id>.png`` plus the index; returns the index."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    entries = []
    for i, im in zip(ids, images):
        write_rgb(folder / f"{i}.png", im)
        entries.append({"id": i, "file": f"{i}.png", "width": int(im.shape[1]), "height": int(im.shape[0])})
    idx = {"schema": "image_set", "color": "srgb8", "images": entries, **(extra or {})}
    write_json(folder / "index.json", idx)
    return idx


def read_mask_set(folder: Path) -> tuple[dict, dict[str, np.ndarray]]:
    """Index and {id: [H, W] uint8 mask} of a mask_set artifact."""
    s = MaskSet.read(folder)
    return dict(s.raw), {i: read_mask(p) for i, p in s.files().items()}


# -- EXR ----------------------------------------------------------------------------------------
def write_exr(path: Path, arr: np.ndarray) -> None:
    """Write a [H, W] float32 array as a single-channel EXR (OpenImageIO; (H, W, 1) layout)."""
    import OpenImageIO as oiio
    a = np.ascontiguousarray(np.asarray(arr, dtype=np.float32).reshape(arr.shape[0], arr.shape[1], 1))
    spec = oiio.ImageSpec(a.shape[1], a.shape[0], 1, oiio.FLOAT)
    spec.attribute("compression", "zip")
    spec.attribute("DateTime", "1970:01:01 00:00:00")  # OIIO stamps the time otherwise: same pixels must give same bytes
    out = oiio.ImageOutput.create(str(path))
    if out is None or not out.open(str(path), spec):
        raise OSError(f"could not open EXR for writing {path}: {oiio.geterror()}")
    ok = out.write_image(a)
    out.close()
    if not ok:
        raise OSError(f"could not write EXR {path}: {oiio.geterror()}")


def read_exr(path: Path) -> np.ndarray:
    """Read the first channel of an EXR as [H, W] float32."""
    import OpenImageIO as oiio
    inp = oiio.ImageInput.open(str(path))
    if inp is None:
        raise OSError(f"could not read EXR {path}: {oiio.geterror()}")
    try:
        a = inp.read_image(0, 0, 0, 1, oiio.FLOAT)
    finally:
        inp.close()
    if a is None:
        raise OSError(f"could not read EXR pixels {path}")
    return np.asarray(a, dtype=np.float32).reshape(a.shape[0], a.shape[1])


# -- PLY ----------------------------------------------------------------------------------------
_PLY_TYPES = {"f4": "float", "f8": "double", "u1": "uchar", "i4": "int", "u4": "uint", "i2": "short", "u2": "ushort"}
_PLY_NP = {"float": "<f4", "float32": "<f4", "double": "<f8", "float64": "<f8", "uchar": "u1", "uint8": "u1",
           "char": "i1", "int8": "i1", "int": "<i4", "int32": "<i4", "uint": "<u4", "uint32": "<u4",
           "short": "<i2", "int16": "<i2", "ushort": "<u2", "uint16": "<u2"}


def write_ply(path: Path, vertices: np.ndarray, faces: np.ndarray | None = None,
              vertex_attrs: dict[str, np.ndarray] | None = None) -> None:
    """Binary little-endian PLY. vertices [N, 3] float; faces [F, 3] int; attrs {name: [N]} arrays
    (uint8 ``red/green/blue``, float ``nx/ny/nz``, int ``track_length``...)."""
    v = np.asarray(vertices, dtype=np.float32).reshape(-1, 3)
    attrs = dict(vertex_attrs or {})
    fields = [("x", "<f4"), ("y", "<f4"), ("z", "<f4")]
    for k, a in attrs.items():
        fields.append((k, np.asarray(a).dtype.newbyteorder("<").str))
    rec = np.empty(len(v), dtype=fields)
    rec["x"], rec["y"], rec["z"] = v[:, 0], v[:, 1], v[:, 2]
    for k, a in attrs.items():
        rec[k] = np.asarray(a).reshape(-1)
    header = ["ply", "format binary_little_endian 1.0", f"element vertex {len(v)}"]
    for k, dt in fields:
        header.append(f"property {_PLY_TYPES[np.dtype(dt).str[1:]]} {k}")
    f_arr = None
    if faces is not None:
        f = np.asarray(faces, dtype=np.int32).reshape(-1, 3)
        f_arr = np.empty(len(f), dtype=[("n", "u1"), ("i", "<i4", (3,))])
        f_arr["n"] = 3
        f_arr["i"] = f
        header += [f"element face {len(f)}", "property list uchar int vertex_indices"]
    header.append("end_header")
    with atomic_write(path, "wb") as fh:
        fh.write(("\n".join(header) + "\n").encode("ascii"))
        fh.write(rec.tobytes())
        if f_arr is not None:
            fh.write(f_arr.tobytes())


def read_ply(path: Path) -> tuple[np.ndarray, np.ndarray | None, dict[str, np.ndarray]]:
    """Read a PLY (binary little-endian or ASCII) -> (vertices [N, 3] float64, faces [F, 3] or None,
    vertex attributes). Faces with more than 3 corners are fan-triangulated."""
    with open(path, "rb") as fh:
        data = fh.read()
    end = data.find(b"end_header")
    if not data.startswith(b"ply") or end < 0:
        raise ValueError(f"{path}: not a PLY file (no 'ply' magic or no end_header)")
    header = data[:end].decode("ascii", "replace").splitlines()
    body = data[data.index(b"\n", end) + 1:]
    fmt = next((l.split()[1] for l in header if l.startswith("format")), "ascii")
    elements: list[tuple[str, int, list]] = []
    for line in header:
        t = line.split()
        if not t:
            continue
        if t[0] == "element":
            elements.append((t[1], int(t[2]), []))
        elif t[0] == "property" and elements:
            elements[-1][2].append(t[1:])
    verts = None
    faces = None
    attrs: dict[str, np.ndarray] = {}
    if fmt == "ascii":
        tokens = body.split()
        pos = 0
        for name, count, props in elements:
            if name == "vertex":
                n = len(props)
                arr = np.array(tokens[pos:pos + n * count], dtype=np.float64).reshape(count, n)
                pos += n * count
                names = [p[-1] for p in props]
                for j, k in enumerate(names):
                    attrs[k] = arr[:, j]
            elif name == "face":
                tri = []
                for _ in range(count):
                    k = int(tokens[pos]); idx = [int(x) for x in tokens[pos + 1:pos + 1 + k]]; pos += 1 + k
                    tri += [[idx[0], idx[j], idx[j + 1]] for j in range(1, k - 1)]
                faces = np.array(tri, dtype=np.int64).reshape(-1, 3)
            else:
                pos += len(props) * count
    else:
        if fmt != "binary_little_endian":
            raise ValueError(f"{path}: PLY format {fmt} not supported (use binary_little_endian or ascii)")
        off = 0
        for name, count, props in elements:
            if props and props[0][0] == "list":
                _, ct, it, _pname = props[0]
                ct_dt, it_dt = np.dtype(_PLY_NP[ct]), np.dtype(_PLY_NP[it])
                # fast path: all triangles
                rec_dt = np.dtype([("n", ct_dt), ("i", it_dt, (3,))])
                if len(props) == 1 and count > 0 and len(body) >= off + count * rec_dt.itemsize:
                    rec = np.frombuffer(body, dtype=rec_dt, count=count, offset=off)
                    if np.all(rec["n"] == 3):
                        if name == "face":
                            faces = rec["i"].astype(np.int64)
                        off += count * rec_dt.itemsize
                        continue
                tri = []
                for _ in range(count):
                    k = int(np.frombuffer(body, ct_dt, 1, off)[0]); off += ct_dt.itemsize
                    idx = np.frombuffer(body, it_dt, k, off); off += k * it_dt.itemsize
                    tri += [[idx[0], idx[j], idx[j + 1]] for j in range(1, k - 1)]
                if name == "face":
                    faces = np.array(tri, dtype=np.int64).reshape(-1, 3)
            else:
                dt = np.dtype([(p[-1], _PLY_NP[p[0]]) for p in props])
                rec = np.frombuffer(body, dtype=dt, count=count, offset=off)
                off += count * dt.itemsize
                if name == "vertex":
                    for k in dt.names:
                        attrs[k] = rec[k].copy()
    if "x" not in attrs:
        raise ValueError(f"{path}: PLY has no vertex x/y/z")
    verts = np.stack([attrs.pop("x"), attrs.pop("y"), attrs.pop("z")], 1).astype(np.float64)
    return verts, faces, attrs
