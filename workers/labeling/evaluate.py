"""Evaluation of labels against ground truth: IoU per instance with one-to-one matching."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from scipy.optimize import linear_sum_assignment


@dataclass(frozen=True)
class Match:
    """One ground-truth instance and the predicted mask assigned to it (pred None: missed)."""

    gt_index: int
    pred_index: int | None
    iou: float


def iou_matrix(pred: Sequence[np.ndarray], gt: Sequence[np.ndarray]) -> np.ndarray:
    """(P, H, W) bool, (G, H, W) bool -> (P, G) IoU."""
    if not len(pred) or not len(gt):
        return np.zeros((len(pred), len(gt)))
    P = np.stack([np.asarray(p, bool).reshape(-1) for p in pred]).astype(np.float32)
    G = np.stack([np.asarray(g, bool).reshape(-1) for g in gt]).astype(np.float32)
    inter = P @ G.T
    union = P.sum(1)[:, None] + G.sum(1)[None, :] - inter
    return np.where(union > 0, inter / np.maximum(union, 1), 0.0)


def match_instances(pred: Sequence[np.ndarray], gt: Sequence[np.ndarray]) -> list[Match]:
    """Assign predictions to ground truth maximising total IoU; every GT gets a Match."""
    M = iou_matrix(pred, gt)
    out = {g: Match(g, None, 0.0) for g in range(len(gt))}
    if M.size:
        rows, cols = linear_sum_assignment(-M)
        for p, g in zip(rows, cols, strict=True):
            if M[p, g] > 0:
                out[g] = Match(int(g), int(p), float(M[p, g]))
    return [out[g] for g in range(len(gt))]
