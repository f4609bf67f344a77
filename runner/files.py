"""Files: written so that a reader or a kill never sees half of one, and digested cheaply on rerun.

One rule for the runner and the stages: ``atomic_write`` opens ``<name>.tmp`` beside the target and
renames it over the target when the block ends without an error (the temp file is removed when
it does not). JSON is written with sorted keys, so equal data gives equal bytes (and digests).

A folder's digest is sha256 over (relative path, sha256 of content) of every file, sorted. The
fingerprint (relative path -> [size, mtime_ns]) detects unchanged folders without reading them: a
receipt stores both, and a per-scene cache file does the same for the scene folder (it is only an
optimisation: a corrupt or missing cache is ignored and rebuilt).
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
from pathlib import Path
from typing import IO, Any, Callable, Iterator

Fingerprint = dict[str, list[int]]


@contextlib.contextmanager
def atomic_write(path: Path, mode: str = "w", fsync: bool = False) -> Iterator[IO]:
    """``with atomic_write(p, "wb") as f: ...`` writes ``p`` all at once or not at all."""
    path = Path(path)
    tmp = path.with_name(path.name + ".tmp")
    try:
        with open(tmp, mode) as f:
            yield f
            if fsync:
                f.flush()
                os.fsync(f.fileno())
        os.replace(tmp, path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


def fsync_dir(path: Path) -> None:
    """Make a rename inside ``path`` durable (best effort: not every filesystem allows it)."""
    with contextlib.suppress(OSError):
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def write_json(path: Path, data: Any, default: Callable[[Any], Any] | None = None, fsync: bool = False) -> None:
    """Atomic JSON (indent 1, sorted keys, trailing newline); ``default`` converts other types."""
    with atomic_write(path, fsync=fsync) as f:
        json.dump(data, f, indent=1, sort_keys=True, default=default)
        f.write("\n")


def read_json(path: Path, default: Any = None) -> Any:
    """Parsed JSON, or ``default`` when the file is missing or not JSON (caches, receipts)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return default


def fingerprint(folder: Path) -> Fingerprint:
    """rel path -> [size, mtime_ns] for every file under ``folder`` (a file: under "."; empty if missing)."""
    folder = Path(folder)
    if folder.is_file():
        return {".": [(st := folder.stat()).st_size, st.st_mtime_ns]}
    out: Fingerprint = {}
    for root, dirs, files in os.walk(folder):
        dirs[:] = [d for d in dirs if d != "__pycache__"]
        for f in files:
            st = os.stat(os.path.join(root, f))
            out[Path(root, f).relative_to(folder).as_posix()] = [st.st_size, st.st_mtime_ns]
    return out


def file_sha(path: Path) -> str:
    with open(path, "rb") as f:
        return hashlib.file_digest(f, "sha256").hexdigest()


def folder_digest(folder: Path, cache: dict[str, list] | None = None) -> tuple[str, Fingerprint, dict[str, list]]:
    """(digest, fingerprint, new cache). ``cache`` maps rel -> [size, mtime_ns, sha] from a previous
    call; files whose size and mtime match are not re-read."""
    folder, h, new_cache = Path(folder), hashlib.sha256(), {}
    fp = fingerprint(folder)
    for rel in sorted(fp):
        old = (cache or {}).get(rel)
        sha = old[2] if old and old[:2] == fp[rel] else file_sha(folder if rel == "." else folder / rel)
        new_cache[rel] = [*fp[rel], sha]
        h.update(f"{rel}\0{sha}\n".encode())
    return h.hexdigest(), fp, new_cache


def text_digest(*parts: str) -> str:
    """sha256 of the parts, one a line."""
    return hashlib.sha256("".join(f"{p}\n" for p in parts).encode()).hexdigest()


def canonical_json(obj) -> str:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), ensure_ascii=True)
