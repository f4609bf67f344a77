"""Writing files so that a reader or a kill never sees half of one: temp file, then rename.

One rule for the runner and the stages: ``atomic_write`` opens ``<name>.tmp`` beside the target and
renames it over the target when the block ends without an error (the temp file is removed when
it does not). JSON is written with sorted keys, so equal data gives equal bytes (and digests).
"""
from __future__ import annotations

import contextlib
import json
import os
from pathlib import Path
from typing import IO, Any, Callable, Iterator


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
