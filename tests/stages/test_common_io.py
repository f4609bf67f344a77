"""Shared artifact I/O: round trips and byte-stable output (the cache relies on identical bytes)."""
from __future__ import annotations

import hashlib
import time

import numpy as np

from stages.common.io import read_exr, read_ply, write_exr, write_ply


def test_exr_round_trip_and_identical_bytes_over_time(tmp_path):
    a = np.random.default_rng(0).random((7, 9)).astype(np.float32)
    write_exr(tmp_path / "a.exr", a)
    time.sleep(1.1)  # OpenImageIO would stamp a different DateTime
    write_exr(tmp_path / "b.exr", a)
    assert np.array_equal(read_exr(tmp_path / "a.exr"), a)
    h = [hashlib.sha256((tmp_path / n).read_bytes()).hexdigest() for n in ("a.exr", "b.exr")]
    assert h[0] == h[1]


def test_ply_round_trip(tmp_path):
    v = np.random.default_rng(1).random((10, 3))
    f = np.array([[0, 1, 2], [2, 3, 4]])
    write_ply(tmp_path / "m.ply", v, f, {"red": np.arange(10, dtype=np.uint8)})
    V, F, A = read_ply(tmp_path / "m.ply")
    assert np.abs(V - v).max() < 1e-6 and F.tolist() == f.tolist() and A["red"].tolist() == list(range(10))
