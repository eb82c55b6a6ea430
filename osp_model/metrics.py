"""The Occ3D metric: one confusion matrix over a split, camera-visible voxels only.

IoU_c = TP / (TP + FP + FN) for the 17 semantic classes 0..16, mIoU = nanmean over them
(a class absent from both prediction and ground truth has no IoU and is skipped); free
(17) takes part in the confusion but not in the mean. Geometric IoU scores occupied
(class != free) against free.
"""

from __future__ import annotations

import numpy as np

from .classes import CLASS_NAMES, FREE, NUM_CLASSES


class OccupancyMetric:
    """Accumulates an 18x18 confusion matrix (rows = ground truth, columns = prediction)."""

    def __init__(self, num_classes: int = NUM_CLASSES):
        self.num_classes = num_classes
        self.confusion = np.zeros((num_classes, num_classes), dtype=np.int64)

    def update(self, pred: np.ndarray, gt: np.ndarray, mask: np.ndarray | None = None) -> None:
        """Add a frame: predicted and true labels of the same shape, and the camera mask."""
        pred = np.asarray(pred).reshape(-1).astype(np.int64)
        gt = np.asarray(gt).reshape(-1).astype(np.int64)
        if pred.shape != gt.shape:
            raise ValueError(f"prediction {pred.shape} and ground truth {gt.shape} differ")
        keep = (gt >= 0) & (gt < self.num_classes)
        if mask is not None:
            keep &= np.asarray(mask).reshape(-1).astype(bool)
        if np.any((pred[keep] < 0) | (pred[keep] >= self.num_classes)):
            raise ValueError("predicted labels out of range")
        idx = gt[keep] * self.num_classes + pred[keep]
        self.confusion += np.bincount(idx, minlength=self.num_classes**2).reshape(self.num_classes, self.num_classes)

    def merge(self, other: OccupancyMetric) -> None:
        self.confusion += other.confusion

    def per_class_iou(self) -> np.ndarray:
        """IoU of every class (NaN where TP + FP + FN = 0)."""
        c = self.confusion.astype(np.float64)
        tp = np.diag(c)
        denom = c.sum(0) + c.sum(1) - tp
        with np.errstate(invalid="ignore", divide="ignore"):
            return np.where(denom > 0, tp / denom, np.nan)

    def miou(self) -> float:
        iou = self.per_class_iou()[:FREE]
        return float(np.nanmean(iou)) if np.any(~np.isnan(iou)) else float("nan")

    def geometric_iou(self) -> float:
        c = self.confusion
        occ = np.arange(self.num_classes) != FREE
        tp = c[np.ix_(occ, occ)].sum()
        fp = c[np.ix_(~occ, occ)].sum()
        fn = c[np.ix_(occ, ~occ)].sum()
        return float(tp / (tp + fp + fn)) if tp + fp + fn else float("nan")

    def summary(self) -> dict:
        iou = self.per_class_iou()
        return {
            "mIoU": self.miou() * 100,
            "geometric_IoU": self.geometric_iou() * 100,
            "per_class": {CLASS_NAMES[i]: (None if np.isnan(iou[i]) else float(iou[i] * 100)) for i in range(FREE)},
            "voxels": int(self.confusion.sum()),
        }

    def table(self) -> str:
        """Markdown table of per-class IoU, mIoU and geometric IoU (percent)."""
        s = self.summary()
        rows = ["| class | IoU |", "|---|---:|"]
        for name, v in s["per_class"].items():
            rows.append(f"| {name} | {'n/a' if v is None else f'{v:.2f}'} |")
        rows.append(f"| **mIoU** | **{s['mIoU']:.2f}** |")
        rows.append(f"| geometric IoU | {s['geometric_IoU']:.2f} |")
        return "\n".join(rows)
