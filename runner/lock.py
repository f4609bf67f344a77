"""One run per scene: ``runs/NAME/.lock`` holds the owner's pid; a lock left by a dead pid is taken over."""
from __future__ import annotations

import json
import os
import socket
import sys
import time
from pathlib import Path

from .errors import RunError


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    # a zombie child counts as dead
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().split(")")[-1].split()[0] != "Z"
    except OSError:
        return True


class SceneLock:
    def __init__(self, path: Path, scene: str):
        self.path = Path(path)
        self.scene = scene
        self.held = False

    def acquire(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        me = {"pid": os.getpid(), "host": socket.gethostname(), "since": time.time()}
        for _ in range(3):
            try:
                fd = os.open(self.path, os.O_CREAT | os.O_EXCL | os.O_WRONLY, 0o644)
            except FileExistsError:
                try:
                    owner = json.loads(self.path.read_text() or "{}")
                except (OSError, json.JSONDecodeError):
                    owner = {}
                pid = int(owner.get("pid", 0) or 0)
                same_host = owner.get("host", socket.gethostname()) == socket.gethostname()
                if pid and same_host and _alive(pid) and pid != os.getpid():
                    raise RunError(f"scene {self.scene!r} is already being run by pid {pid} (lock {self.path}); "
                                   "wait for it to finish, or stop it and rerun")
                if pid and not same_host:
                    raise RunError(f"scene {self.scene!r} is locked by pid {pid} on host {owner.get('host')} "
                                   f"({self.path}); delete the lock if that run is gone")
                print(f"warning: taking over the stale lock {self.path} of dead pid {pid or '?'}", file=sys.stderr)
                try:
                    os.unlink(self.path)
                except FileNotFoundError:
                    pass
                continue
            with os.fdopen(fd, "w") as f:
                json.dump(me, f)
            self.held = True
            return
        raise RunError(f"could not take the lock {self.path}; another run keeps taking it")

    def release(self) -> None:
        if self.held:
            try:
                owner = json.loads(self.path.read_text())
                if owner.get("pid") == os.getpid():
                    os.unlink(self.path)
            except (OSError, json.JSONDecodeError):
                pass
            self.held = False

    def __enter__(self) -> "SceneLock":
        self.acquire()
        return self

    def __exit__(self, *exc) -> None:
        self.release()
