"""Loading optional ONNX models by path and checking their declared I/O before anything runs.

The masks stage's ONNX backends and the sfm stage's learned features/matcher go through
``load_model``: a missing file, a file that is not ONNX, or a model whose inputs/outputs do not have
the declared rank fails with one ``StageInputError`` line naming the model and what was expected. Sessions run on CPU with the
stage's thread budget (GPU when onnxruntime has CUDA and the stage was given one).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from runner.context import StageInputError


@dataclass
class OnnxModel:
    """An onnxruntime session plus the role it plays (used in error messages)."""

    role: str
    path: Path
    session: object
    inputs: list   # onnxruntime NodeArg (name, shape, type)
    outputs: list

    def input_hw(self, index: int = 0) -> tuple[int, int] | None:
        """Fixed (H, W) of a [N, C, H, W] input, or None when the model takes any size."""
        shp = self.inputs[index].shape
        h, w = shp[2], shp[3]
        return (int(h), int(w)) if isinstance(h, int) and isinstance(w, int) and h > 0 and w > 0 else None

    def run(self, feeds: dict[str, np.ndarray]) -> list[np.ndarray]:
        try:
            return self.session.run(None, feeds)
        except Exception as e:  # onnxruntime raises its own exception types
            msg = str(e).splitlines()[0] if str(e) else type(e).__name__
            raise StageInputError(f"{self.role} model {self.path}: inference failed ({msg}); "
                                  f"expected inputs {self.describe()}") from None

    def describe(self) -> str:
        return ", ".join(f"{a.name}{list(a.shape)}" for a in self.inputs)


def load_model(path: str | Path, role: str, input_ranks: tuple[int, ...], output_ranks: tuple[int, ...] = (),
               min_outputs: int = 1, threads: int = 2) -> OnnxModel:
    """Open ``path`` with onnxruntime and check the rank of each input (and leading outputs).

    ``input_ranks`` lists the expected rank of each input in order; ``output_ranks`` those of the
    first outputs (a rank of -1 accepts any). Raises StageInputError in one line on any mismatch.
    """
    p = Path(path)
    expect = f"expected {len(input_ranks)} input(s) of rank {list(input_ranks)}"
    if not p.is_file():
        raise StageInputError(f"{role} model {p}: file not found; give an existing .onnx path or leave the param empty")
    import onnxruntime as ort
    opts = ort.SessionOptions()
    opts.intra_op_num_threads = max(1, int(threads))
    opts.inter_op_num_threads = 1
    opts.log_severity_level = 3
    try:
        sess = ort.InferenceSession(str(p), sess_options=opts, providers=["CPUExecutionProvider"])
    except Exception as e:
        msg = str(e).splitlines()[0][:200] if str(e) else type(e).__name__
        raise StageInputError(f"{role} model {p}: not a loadable ONNX model ({msg}); {expect}") from None
    ins, outs = sess.get_inputs(), sess.get_outputs()
    got = f"got inputs {[(a.name, a.shape) for a in ins]}, outputs {[(a.name, a.shape) for a in outs]}"
    if len(ins) != len(input_ranks) or any(len(a.shape) != r for a, r in zip(ins, input_ranks)):
        raise StageInputError(f"{role} model {p}: {expect}; {got}")
    if len(outs) < max(min_outputs, len(output_ranks)) or any(
            r >= 0 and len(a.shape) != r for a, r in zip(outs, output_ranks)):
        raise StageInputError(f"{role} model {p}: expected at least {max(min_outputs, len(output_ranks))} "
                              f"output(s) of rank {list(output_ranks)}; {got}")
    return OnnxModel(role, p, sess, ins, outs)


def to_nchw(rgb: np.ndarray, size_hw: tuple[int, int] | None = None, mean: tuple[float, ...] = (0.0, 0.0, 0.0),
            std: tuple[float, ...] = (1.0, 1.0, 1.0)) -> np.ndarray:
    """uint8 RGB [H, W, 3] -> float32 [1, 3, h, w] in [0, 1], optionally resized, then (x - mean) / std."""
    import cv2
    x = rgb
    if size_hw is not None and (rgb.shape[0], rgb.shape[1]) != tuple(size_hw):
        x = cv2.resize(rgb, (size_hw[1], size_hw[0]), interpolation=cv2.INTER_AREA)
    x = x.astype(np.float32) / 255.0
    x = (x - np.asarray(mean, np.float32)) / np.asarray(std, np.float32)
    return np.ascontiguousarray(x.transpose(2, 0, 1)[None])
