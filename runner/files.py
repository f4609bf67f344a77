"""Files: written so that a reader or a kill never sees half of one (``atomic_write``, the one rule
for the runner and the stages), digested cheaply on rerun, the scene lock, and a scene's runs folder
(``RunsFolder``: files only, no pipeline). A folder's digest is sha256 over (relative path, sha256 of
content) of every file, sorted; its fingerprint tells it unchanged.

    runs/NAME/<stage>/<output>/...    published outputs (one folder per declared output)
    runs/NAME/<stage>/_stage.json     receipt: key, code/params/input digests, output digests, timings
    runs/NAME/<stage>/log.txt         the stage's log (also kept when it fails, beside _failed.json)
    runs/NAME/.scratch/<stage>/       where a running stage writes; renamed into place when valid
    runs/NAME/.checkpoints/<stage>/<key>/   survives an interruption of the same key
    runs/NAME/.lock                   one run per scene
"""
from __future__ import annotations

import contextlib
import hashlib
import json
import os
import shutil
import socket
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Callable, Iterator

import psutil

from .context import RunError

Fingerprint = dict[str, list[int]]
RECEIPT = "_stage.json"
FAILED = "_failed.json"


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


@contextlib.contextmanager
def scene_lock(path: Path, scene: str) -> Iterator[None]:
    """One run per scene: a live owner's lock (pid, host) is refused, a dead one's taken over; removed on exit."""
    path.parent.mkdir(parents=True, exist_ok=True)
    host = socket.gethostname()
    for _ in range(3):
        try:
            fd = os.open(path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
        except FileExistsError:
            owner = read_json(path)
            owner = owner if isinstance(owner, dict) else {}
            pid = int(owner.get("pid", 0) or 0)
            if pid and owner.get("host", host) != host:
                raise RunError(f"scene {scene!r} is locked by pid {pid} on host {owner.get('host')} "
                               f"({path}); delete the lock if that run is gone") from None
            if pid and _alive(pid) and pid != os.getpid():
                raise RunError(f"scene {scene!r} is already being run by pid {pid} (lock {path}); "
                               "wait for it to finish, or stop it and rerun") from None
            print(f"warning: taking over the stale lock {path} of dead pid {pid or '?'}", file=sys.stderr)
            path.unlink(missing_ok=True)
            continue
        with os.fdopen(fd, "w") as f:
            json.dump({"pid": os.getpid(), "host": host, "since": time.time()}, f)
        break
    else:
        raise RunError(f"could not take the lock {path}; another run keeps taking it")
    try:
        yield
    finally:
        if (read_json(path) or {}).get("pid") == os.getpid():
            path.unlink(missing_ok=True)


@dataclass
class RunsFolder:
    root: Path   # runs/NAME

    def stage_dir(self, stage: str) -> Path:
        return self.root / stage

    def output_dir(self, stage: str, output: str) -> Path:
        """Where ``stage`` publishes its output ``output`` (whether or not it has run)."""
        return self.stage_dir(stage) / output

    def scratch(self, stage: str) -> Path:
        return self.root / ".scratch" / stage

    def checkpoints(self, stage: str, key: str | None = None) -> Path:
        d = self.root / ".checkpoints" / stage
        return d / key[:16] if key else d

    def receipt(self, stage: str) -> dict | None:
        r = read_json(self.stage_dir(stage) / RECEIPT)
        return r if isinstance(r, dict) and r.get("key") else None

    def failure(self, stage: str) -> dict | None:
        """The failure marker, when it is newer than the receipt."""
        f, rec = read_json(self.stage_dir(stage) / FAILED), self.receipt(stage)
        return f if isinstance(f, dict) and (not rec or f.get("time", 0) > rec.get("finished_ts", 0)) else None

    def outputs_changed(self, stage: str, receipt: dict) -> str:
        """How the published outputs differ from the receipt ('' if not): by fingerprint, then content hash."""
        for name, o in receipt.get("outputs", {}).items():
            folder = self.output_dir(stage, name)
            if fingerprint(folder) == o.get("files"):
                continue
            if not folder.exists():
                return f"output {name} is missing"
            if folder_digest(folder)[0] != o.get("digest"):
                return f"output {name} was modified after publishing"
        return ""

    def snapshot(self) -> dict[str, tuple]:
        """Fingerprint of the published stages (not scratch or checkpoints), to catch stray writes."""
        dirs = sorted(self.root.iterdir()) if self.root.is_dir() else []
        return {f"{d.name}/{rel}": tuple(v) for d in dirs if d.is_dir() and not d.name.startswith(".")
                for rel, v in fingerprint(d).items()}

    def publish(self, stage: str, receipt: dict) -> None:
        """Receipt into the scratch folder, then the scratch folder renamed into place. A kill
        between the two renames leaves no stage folder: the stage is 'missing' and reruns."""
        scratch, final = self.scratch(stage), self.stage_dir(stage)
        write_json(scratch / RECEIPT, receipt, fsync=True)
        trash = self.root / ".trash" / f"{stage}-{os.getpid()}-{time.monotonic_ns()}"
        if final.exists():
            trash.parent.mkdir(parents=True, exist_ok=True)
            os.rename(final, trash)
        if os.environ.get("RUNNER_TEST_PUBLISH_PAUSE"):   # lets the kill soak hit mid-publish
            time.sleep(float(os.environ["RUNNER_TEST_PUBLISH_PAUSE"]))
        os.rename(scratch, final)
        with contextlib.suppress(OSError):   # the rename made durable (best effort: not every filesystem allows it)
            fd = os.open(final.parent, os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        shutil.rmtree(trash, ignore_errors=True)
        shutil.rmtree(self.checkpoints(stage), ignore_errors=True)

    def fail(self, stage: str, key: str, cause: str) -> None:
        """Keep the log and a failure marker in the stage folder; drop the scratch folder."""
        d = self.stage_dir(stage)
        d.mkdir(parents=True, exist_ok=True)
        log = self.scratch(stage) / "log.txt"
        if log.exists():
            shutil.copyfile(log, d / "log.txt")
        write_json(d / FAILED, {"stage": stage, "key": key, "cause": cause, "time": time.time()})
        shutil.rmtree(self.scratch(stage), ignore_errors=True)

    def adopt(self, src: RunsFolder, stage: str) -> bool:
        """Copy ``src``'s published ``stage`` here, mtimes kept so the receipt's fingerprints match and a run
        here sees it cached when it computes the same key; False when ``src`` has not published ``stage``."""
        rec, target = src.receipt(stage), self.stage_dir(stage)
        if rec is None:
            return False
        if target.exists() and self.receipt(stage) != rec:
            shutil.rmtree(target)
        if not target.exists():
            shutil.copytree(src.stage_dir(stage), target, copy_function=shutil.copy2)
        return True

    def clean(self, stage: str | None = None) -> list[str]:
        targets = [self.stage_dir(stage), self.scratch(stage), self.checkpoints(stage)] if stage else [self.root]
        removed = [str(t) for t in targets if t.exists()]
        for t in removed:
            shutil.rmtree(t)
        return removed
