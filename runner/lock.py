"""One run per scene: ``runs/NAME/.lock`` holds the owner's pid; a lock left by a dead pid is taken over."""
from __future__ import annotations

import json
import os
import socket
import sys
import time
from pathlib import Path

import psutil

from .errors import RunError
from .files import read_json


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
