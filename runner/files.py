"""Files: written so that a reader or a kill never sees half of one (``atomic_write``, the one rule
for the runner and the stages), digested cheaply on rerun, and the scene lock. A folder's digest is
sha256 over (relative path, sha256 of content) of every file, sorted; its fingerprint tells it unchanged."""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import socket
import sys
import time
from pathlib import Path
from typing import IO, Any, Callable, Iterator

import psutil

from .context import RunError

Fingerprint = dict[str, list[int]]


@contextlib.contextmanager
def atomic_write(path: Path, mode: str = "w", fsync: bool = False) -> Iterator[IO]:
    """``with atomic_write(p, "wb") as f: ...`` writes ``p`` all at once or not at all (through a temp
    file beside it that carries the pid, so two processes writing one file never share it)."""
    path = Path(path)
    tmp = path.with_name(f"{path.name}.{os.getpid()}.tmp")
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


def read_json(path: Path) -> Any:
    """Parsed JSON, or None when the file is missing or not JSON (caches, receipts)."""
    try:
        return json.loads(Path(path).read_text())
    except (OSError, json.JSONDecodeError, UnicodeDecodeError):
        return None


def fingerprint(folder: Path) -> Fingerprint:
    """rel path -> [size, mtime_ns] for every file under ``folder`` (a file: under "."; empty if missing)."""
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


def _alive(pid: int) -> bool:
    """Whether ``pid`` runs on this host (a zombie child counts as dead)."""
    try:
        return psutil.Process(pid).status() != psutil.STATUS_ZOMBIE
    except psutil.NoSuchProcess:
        return False
    except psutil.Error:   # not ours to inspect: it exists
        return True


class SceneLock:
    def __init__(self, path: Path, scene: str):
        self.path, self.scene, self.held = Path(path), scene, False

    def acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        host = socket.gethostname()
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                owner = read_json(self.path)
                owner = owner if isinstance(owner, dict) else {}
                pid = int(owner.get("pid", 0) or 0)
                if pid and owner.get("host", host) != host:
                    raise RunError(f"scene {self.scene!r} is locked by pid {pid} on host {owner.get('host')} "
                                   f"({self.path}); delete the lock if that run is gone") from None
                if pid and _alive(pid) and pid != os.getpid():
                    raise RunError(f"scene {self.scene!r} is already being run by pid {pid} (lock {self.path}); "
                                   "wait for it to finish, or stop it and rerun") from None
                print(f"warning: taking over the stale lock {self.path} of dead pid {pid or '?'}", file=sys.stderr)
                self.path.unlink(missing_ok=True)
                continue
            with os.fdopen(fd, "w") as f:
                json.dump({"pid": os.getpid(), "host": host, "since": time.time()}, f)
            self.held = True
            return
        raise RunError(f"could not take the lock {self.path}; another run keeps taking it")

    def release(self) -> None:
        if self.held and (read_json(self.path) or {}).get("pid") == os.getpid():
            self.path.unlink(missing_ok=True)
        self.held = False

    def __enter__(self) -> "SceneLock":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
