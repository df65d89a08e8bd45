"""Pose and keypoint metrics.

ADD: mean distance (m) between keypoints `(K, 3)` (base frame) moved by the estimated and by the
true `T_cam_base`. AUC of ADD (DREAM protocol): the area under the curve "fraction of frames with
ADD < t" for t in [0, 0.1 m], trapezoid rule on 1e-5 m steps, normalised to [0, 1]; frames
without an estimate count as failures (ADD = inf) in the denominator. The CtRNet variant
leaves failed frames out of the denominator.
"""

from __future__ import annotations

import numpy as np


def transform(T: np.ndarray, p: np.ndarray) -> np.ndarray:
    return p @ T[:3, :3].T + T[:3, 3]


def add_error(T_est: np.ndarray | None, T_true: np.ndarray, points_base: np.ndarray) -> float:
    """ADD (m) of one frame; inf when there is no estimate."""
    if T_est is None:
        return float("inf")
    return float(np.linalg.norm(transform(T_est, points_base) - transform(T_true, points_base), axis=1).mean())


def auc_add(add_m, max_threshold_m: float = 0.1, step_m: float = 1e-5, count_failures: bool = True) -> float:
    """AUC of ADD in [0, 1] (see the module docstring). `add_m`: per-frame ADD, inf for failures."""
    a = np.asarray(add_m, dtype=np.float64)
    if not count_failures:
        a = a[np.isfinite(a)]
    if len(a) == 0:
        return 0.0
    t = np.arange(0.0, max_threshold_m + step_m / 2, step_m)
    frac = (a[None, :] < t[:, None]).mean(1)
    return float(np.trapezoid(frac, t) / max_threshold_m)


def rotation_error_deg(R_est: np.ndarray, R_true: np.ndarray) -> float:
    c = (np.trace(R_est.T @ R_true) - 1.0) / 2.0
    return float(np.degrees(np.arccos(np.clip(c, -1.0, 1.0))))


def translation_error_m(T_est: np.ndarray, T_true: np.ndarray) -> float:
    return float(np.linalg.norm(T_est[:3, 3] - T_true[:3, 3]))


def pose_errors(T_est: np.ndarray | None, T_true: np.ndarray) -> dict:
    if T_est is None:
        return {"rotation_deg": float("inf"), "translation_m": float("inf")}
    return {"rotation_deg": rotation_error_deg(T_est[:3, :3], T_true[:3, :3]), "translation_m": translation_error_m(T_est, T_true)}


def pck(errors_px, threshold_px: float) -> float:
    """Fraction of keypoint errors below a threshold (px); nan for no keypoints."""
    e = np.asarray(errors_px, dtype=np.float64)
    return float((e < threshold_px).mean()) if len(e) else float("nan")


def mask_iou(a: np.ndarray, b: np.ndarray) -> float:
    """Intersection over union of two boolean masks (1.0 when both are empty)."""
    a, b = np.asarray(a, dtype=bool), np.asarray(b, dtype=bool)
    union = np.logical_or(a, b).sum()
    return float(np.logical_and(a, b).sum() / union) if union else 1.0


def summarize_add(add_m) -> dict:
    """AUC (both protocols), mean / median ADD of successful frames and the success rate."""
    a = np.asarray(add_m, dtype=np.float64)
    ok = a[np.isfinite(a)]
    return {
        "auc_add": auc_add(a),
        "auc_add_ctrnet": auc_add(a, count_failures=False),
        "mean_add_m": float(ok.mean()) if len(ok) else float("inf"),
        "median_add_m": float(np.median(ok)) if len(ok) else float("inf"),
        "success_rate": float(len(ok) / len(a)) if len(a) else 0.0,
        "frames": int(len(a)),
    }
