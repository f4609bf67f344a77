"""Distractor detection: boxes of people (and animals, vehicles) in one image.

Default: OpenCV's HOG + linear-SVM people detector (Dalal & Triggs), run on an upscaled copy so that
people down to ``min_height`` pixels fill its 64x128 window, then greedy NMS that also counts how
many raw windows support each kept box (single isolated hits are mostly facade texture).
Optional: a YOLO-style ONNX detector by path: input [1, 3, S, S] RGB in [0, 1], letterboxed with
grey 114; output either [1, 4 + nc, N] (YOLOv8 / v11: cx, cy, w, h, class scores) or
[1, N, 5 + nc] (YOLOv5: cx, cy, w, h, objectness, class scores), in letterboxed input pixels;
``layout`` auto tells them apart by which axis is longer (N boxes >> channels in real models).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from runner.context import StageInputError

from stages.common.onnx_models import OnnxModel, load_model

#: COCO-80 class ids of the distractor groups a YOLO detector may report
COCO_GROUPS = {"person": (0,), "vehicle": (1, 2, 3, 4, 5, 6, 7, 8),
               "animal": (14, 15, 16, 17, 18, 19, 20, 21, 22, 23)}


@dataclass(frozen=True)
class Detection:
    box: tuple[float, float, float, float]  # x0, y0, x1, y1 in image pixels
    score: float
    label: str
    support: int = 1


def iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU of one box a [4] against boxes b [N, 4] (x0, y0, x1, y1)."""
    x0, y0 = np.maximum(a[0], b[:, 0]), np.maximum(a[1], b[:, 1])
    x1, y1 = np.minimum(a[2], b[:, 2]), np.minimum(a[3], b[:, 3])
    inter = np.clip(x1 - x0, 0, None) * np.clip(y1 - y0, 0, None)
    area = lambda c: (c[..., 2] - c[..., 0]) * (c[..., 3] - c[..., 1])
    return inter / np.maximum(area(a) + area(b) - inter, 1e-9)


def nms(boxes: np.ndarray, scores: np.ndarray, iou_thr: float) -> list[tuple[int, int]]:
    """Greedy NMS -> [(kept index, number of raw boxes it suppressed incl. itself)], best first."""
    order = np.argsort(-scores)
    keep = []
    while order.size:
        i = order[0]
        ov = iou(boxes[i], boxes[order[1:]]) if order.size > 1 else np.zeros(0)
        sup = order[1:][ov > iou_thr]
        keep.append((int(i), 1 + int(sup.size)))
        order = order[1:][ov <= iou_thr]
    return keep


def detect_hog(rgb: np.ndarray, min_height: int = 64, threshold: float = 0.5, min_support: int = 2,
               nms_iou: float = 0.3, max_side: int = 2400) -> list[Detection]:
    """People boxes by HOG: upscale so a ``min_height`` px person spans ~96 px, NMS, support filter."""
    import cv2
    h, w = rgb.shape[:2]
    scale = float(np.clip(96.0 / max(min_height, 1), 1.0, 4.0))
    scale = min(scale, max_side / max(h, w)) if max(h, w) * scale > max_side else scale
    img = cv2.resize(rgb, (round(w * scale), round(h * scale)), interpolation=cv2.INTER_LINEAR) if scale != 1 else rgb
    if img.shape[0] < 128 or img.shape[1] < 64:
        return []
    hog = cv2.HOGDescriptor()
    hog.setSVMDetector(cv2.HOGDescriptor_getDefaultPeopleDetector())
    rects, weights = hog.detectMultiScale(img, hitThreshold=0.0, winStride=(8, 8), padding=(8, 8),
                                          scale=1.05, groupThreshold=0)
    if len(rects) == 0:
        return []
    r = np.asarray(rects, np.float64).reshape(-1, 4)
    s = np.asarray(weights, np.float64).reshape(-1)
    boxes = np.stack([r[:, 0], r[:, 1], r[:, 0] + r[:, 2], r[:, 1] + r[:, 3]], 1) / scale
    ok = s >= threshold * 0.5  # weak windows still count as support for a strong one
    boxes, s = boxes[ok], s[ok]
    out = []
    for i, sup in nms(boxes, s, nms_iou):
        if s[i] >= threshold and sup >= min_support:
            out.append(Detection(tuple(float(v) for v in boxes[i]), float(s[i]), "person", sup))
    return out


class OnnxDetector:
    """A YOLO-style ONNX detector; ``classes`` are COCO group names (person, animal, vehicle) or
    explicit class ids when ``class_ids`` is given."""

    def __init__(self, path: str, classes: tuple[str, ...], class_ids: tuple[int, ...] = (),
                 score_thr: float = 0.35, nms_iou: float = 0.5, size: int = 640, threads: int = 2,
                 layout: str = "auto"):
        self.model: OnnxModel = load_model(path, "detector", (4,), (3,), threads=threads)
        self.layout = layout
        hw = self.model.input_hw()
        self.size = hw if hw is not None else (size, size)
        self.score_thr, self.nms_iou = score_thr, nms_iou
        if class_ids:
            self.ids = {int(c): f"class{int(c)}" for c in class_ids}
        else:
            bad = [c for c in classes if c not in COCO_GROUPS]
            if bad:
                raise StageInputError(f"masks.detect_classes: unknown group(s) {bad}; use person, animal, vehicle "
                                      "or give detector_class_ids")
            self.ids = {i: c for c in classes for i in COCO_GROUPS[c]}

    def __call__(self, rgb: np.ndarray) -> list[Detection]:
        import cv2
        h, w = rgb.shape[:2]
        S_h, S_w = self.size
        r = min(S_h / h, S_w / w)
        nh, nw = round(h * r), round(w * r)
        top, left = (S_h - nh) // 2, (S_w - nw) // 2
        canvas = np.full((S_h, S_w, 3), 114, np.uint8)
        canvas[top:top + nh, left:left + nw] = cv2.resize(rgb, (nw, nh), interpolation=cv2.INTER_LINEAR)
        x = np.ascontiguousarray(canvas.astype(np.float32).transpose(2, 0, 1)[None] / 255.0)
        y = np.asarray(self.model.run({self.model.inputs[0].name: x})[0], np.float32)[0]
        v8 = self.layout == "v8" or (self.layout == "auto" and y.shape[0] < y.shape[1])  # boxes outnumber channels
        if v8:                       # [4 + nc, N]
            pred = y.T
            nc = pred.shape[1] - 4
            cls = pred[:, 4:]
        else:                        # [N, 5 + nc]
            pred = y
            nc = pred.shape[1] - 5
            cls = pred[:, 5:] * pred[:, 4:5]
        if nc < 1 or max(self.ids) >= nc:
            raise StageInputError(f"detector model {self.model.path}: output {list(y.shape)} has {nc} classes but "
                                  f"class id {max(self.ids)} is wanted; expected [1, 4+nc, N] or [1, N, 5+nc] "
                                  "(set masks.detector_class_ids for a non-COCO model)")
        ids = np.array(sorted(self.ids))
        sc = cls[:, ids]
        best = sc.argmax(1)
        score = sc[np.arange(len(sc)), best]
        ok = score >= self.score_thr
        if not ok.any():
            return []
        cx, cy, bw, bh = pred[ok, 0], pred[ok, 1], pred[ok, 2], pred[ok, 3]
        boxes = np.stack([cx - bw / 2 - left, cy - bh / 2 - top, cx + bw / 2 - left, cy + bh / 2 - top], 1) / r
        boxes = np.clip(boxes, 0, [w, h, w, h])
        score, lab = score[ok], ids[best[ok]]
        return [Detection(tuple(float(v) for v in boxes[i]), float(score[i]), self.ids[int(lab[i])], sup)
                for i, sup in nms(boxes, score, self.nms_iou)]
