"""Perspective-n-Point: OpenCV SQPnP inside RANSAC, then confidence-weighted Levenberg-Marquardt,
with degeneracy checks and a pose covariance from the final Jacobian.

Points: `object_points (N, 3)` in the object (robot base) frame, m; `image_points (N, 2)` px.
The result is `T_cam_obj` (4x4) or `None` with a `reason`.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import numpy as np

MIN_POINTS = 4


@dataclass
class PnPResult:
    """`T_cam_obj (4, 4)` or None; `inliers (N,)` bool; `rmse_px` of weighted inliers;
    `cov (6, 6)` of (rotation vector rad, translation m) when estimable; `reason` when it failed."""

    T_cam_obj: np.ndarray | None
    inliers: np.ndarray
    rmse_px: float = float("nan")
    cov: np.ndarray | None = None
    reason: str | None = None
    num_points: int = 0
    extras: dict = field(default_factory=dict)

    @property
    def ok(self) -> bool:
        return self.T_cam_obj is not None

    def std_translation_m(self) -> float:
        return float(np.sqrt(np.trace(self.cov[3:, 3:]))) if self.cov is not None else float("nan")

    def std_rotation_deg(self) -> float:
        return float(np.degrees(np.sqrt(np.trace(self.cov[:3, :3])))) if self.cov is not None else float("nan")


def _to_T(rvec: np.ndarray, tvec: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64).reshape(3, 1))[0]
    T[:3, 3] = np.asarray(tvec, dtype=np.float64).reshape(3)
    return T


def degeneracy(object_points: np.ndarray) -> str | None:
    """Why these 3D points cannot fix a pose (fewer than 4, fewer than 4 distinct positions, or
    nearly collinear), else None."""
    if len(object_points) < MIN_POINTS:
        return f"only {len(object_points)} usable keypoint(s); PnP needs at least {MIN_POINTS}"
    distinct = len(np.unique(np.round(np.asarray(object_points, dtype=np.float64) / 1e-6), axis=0))  # 1 micrometre
    if distinct < MIN_POINTS:
        return f"the usable keypoints sit at only {distinct} distinct 3D positions (the same points in frames of one joint configuration); PnP needs at least {MIN_POINTS}"
    centred = object_points - object_points.mean(0)
    s = np.linalg.svd(centred, compute_uv=False)
    if s[0] < 1e-6 or s[1] / s[0] < 1e-3:
        return "the usable keypoints are (nearly) collinear, so the pose is not determined"
    return None


def refine_weighted(object_points, image_points, K, rvec, tvec, weights=None, dist=None, iterations: int = 20):
    """Weighted Levenberg-Marquardt on the reprojection error. Returns (rvec, tvec, J, r) at the optimum,
    where J `(2N, 6)` and r `(2N,)` are the weighted Jacobian and residuals."""
    obj = np.ascontiguousarray(object_points, dtype=np.float64).reshape(-1, 1, 3)
    img = np.asarray(image_points, dtype=np.float64).reshape(-1, 2)
    w = np.ones(len(img)) if weights is None else np.asarray(weights, dtype=np.float64)
    sw = np.repeat(np.sqrt(w), 2)
    dist = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64)
    rvec, tvec = np.asarray(rvec, dtype=np.float64).reshape(3), np.asarray(tvec, dtype=np.float64).reshape(3)
    lam = 1e-3

    def residual(rv, tv):
        proj, jac = cv2.projectPoints(obj, rv, tv, K, dist)
        r = (proj.reshape(-1, 2) - img).reshape(-1) * sw
        return r, jac[:, :6] * sw[:, None]

    r, J = residual(rvec, tvec)
    cost = r @ r
    for _ in range(iterations):
        H = J.T @ J
        g = J.T @ r
        try:
            delta = -np.linalg.solve(H + lam * np.diag(np.diag(H) + 1e-9), g)
        except np.linalg.LinAlgError:
            break
        rv2, tv2 = rvec + delta[:3], tvec + delta[3:]
        r2, J2 = residual(rv2, tv2)
        c2 = r2 @ r2
        if c2 < cost:
            rvec, tvec, r, J, cost = rv2, tv2, r2, J2, c2
            lam = max(lam / 10, 1e-9)
            if np.abs(delta).max() < 1e-10:
                break
        else:
            lam *= 10
            if lam > 1e8:
                break
    return rvec, tvec, J, r


def _as_points(a, dim: int, name: str) -> np.ndarray:
    arr = np.asarray(a)
    if arr.dtype == object or not np.issubdtype(arr.dtype, np.number):
        raise ValueError(f"solve_pnp: {name} must be numbers, got dtype {arr.dtype}")
    if arr.ndim != 2 or arr.shape[1] != dim:
        raise ValueError(f"solve_pnp: {name} must have shape (N, {dim}), got {arr.shape}")
    return arr.astype(np.float64)


def solve_pnp(
    object_points: np.ndarray,
    image_points: np.ndarray,
    K: np.ndarray,
    weights: np.ndarray | None = None,
    dist: np.ndarray | None = None,
    ransac: bool = True,
    reprojection_threshold_px: float = 8.0,
    ransac_iterations: int = 300,
    seed: int = 0,
) -> PnPResult:
    """Robust PnP. See the module docstring for conventions. When RANSAC finds no consensus the
    pose is solved on all points and `extras["ransac_fallback"]` is True.

    Three steps: an initial pose (RANSAC SQPnP, else SQPnP on all points), weighted
    Levenberg-Marquardt on its inliers with one re-selection of inliers under the refined pose,
    and the covariance of the result. Raises `ValueError` naming the argument for inputs of the
    wrong shape or type."""
    obj, img, K, w, dist_cv = _checked_inputs(object_points, image_points, K, weights, dist)
    n = len(obj)
    finite = np.isfinite(obj).all(1) & np.isfinite(img).all(1) & np.isfinite(w) & (w > 0)
    inliers = np.zeros(n, dtype=bool)
    reason = degeneracy(obj[finite])
    if reason:
        return PnPResult(None, inliers, reason=reason, num_points=int(finite.sum()))
    idx = np.nonzero(finite)[0]
    o, i2, wi = np.ascontiguousarray(obj[idx]), np.ascontiguousarray(img[idx]), w[idx]
    start = _initial_pose(o, i2, K, dist_cv, ransac, reprojection_threshold_px, ransac_iterations, seed)
    if start is None:
        return PnPResult(None, inliers, reason="PnP solver found no pose", num_points=len(idx))
    rvec, tvec, sel, fallback = start
    if degeneracy(o[sel]):
        return PnPResult(None, inliers, reason="the RANSAC inliers are degenerate: " + degeneracy(o[sel]), num_points=len(idx))
    rvec, tvec, J, r, sel = _refine_and_reselect(o, i2, K, dist_cv, wi, rvec, tvec, sel, reprojection_threshold_px)
    T = _to_T(rvec, tvec)
    z = (o[sel] @ T[:3, :3].T + T[:3, 3])[:, 2]
    if not np.all(np.isfinite(T)) or np.any(z <= 0):
        return PnPResult(None, inliers, reason="the pose puts keypoints behind the camera", num_points=len(idx))
    inliers[idx[sel]] = True
    cov, rmse = _covariance(J, r, wi[sel])
    return PnPResult(T, inliers, rmse, cov, None, len(idx), extras={"ransac_fallback": fallback})


def _checked_inputs(object_points, image_points, K, weights, dist):
    """`(obj (N, 3), img (N, 2), K (3, 3), weights (N,), dist (>= 5,))` as float arrays;
    `ValueError` naming the argument otherwise."""
    obj, img = _as_points(object_points, 3, "object_points"), _as_points(image_points, 2, "image_points")
    if len(obj) != len(img):
        raise ValueError(f"solve_pnp: object_points has {len(obj)} points but image_points has {len(img)}")
    K = np.asarray(K)
    if K.shape != (3, 3) or not np.issubdtype(K.dtype, np.number) or not np.all(np.isfinite(K)):
        raise ValueError(f"solve_pnp: K must be a finite 3x3 matrix, got shape {K.shape}")
    if dist is not None and np.asarray(dist).size not in (4, 5, 8, 12, 14):
        raise ValueError(f"solve_pnp: dist must hold 4, 5, 8, 12 or 14 coefficients, got {np.asarray(dist).size}")
    w = np.ones(len(obj)) if weights is None else np.asarray(weights, dtype=np.float64).reshape(-1)
    dist_cv = np.zeros(5) if dist is None else np.asarray(dist, dtype=np.float64)
    return obj, img, np.asarray(K, dtype=np.float64), w, dist_cv


def _initial_pose(o, i2, K, dist_cv, ransac: bool, thr_px: float, iterations: int, seed: int):
    """`(rvec, tvec, inliers (N,), ransac_fallback)` from RANSAC SQPnP, or from SQPnP on all points
    when RANSAC is off, has too few points or finds no consensus; None when both fail."""
    tried = ransac and len(o) > MIN_POINTS + 1
    # OpenCV's SQPnP asserts on (nearly) degenerate point sets, which RANSAC's minimal samples
    # can be even when the whole set is not (points repeated or on a line): that counts as no
    # consensus, and a degenerate whole set as no pose
    if tried:
        cv2.setRNGSeed(seed)
        try:
            ok, rvec, tvec, inl = cv2.solvePnPRansac(o, i2, K, dist_cv, iterationsCount=iterations, reprojectionError=thr_px, confidence=0.999, flags=cv2.SOLVEPNP_SQPNP)
        except cv2.error:
            ok, inl = False, None
        if ok and inl is not None and len(inl) >= MIN_POINTS:
            sel = np.zeros(len(o), dtype=bool)
            sel[inl.reshape(-1)] = True
            return rvec, tvec, sel, False
    try:
        ok, rvec, tvec = cv2.solvePnP(o, i2, K, dist_cv, flags=cv2.SOLVEPNP_SQPNP)
    except cv2.error:
        return None
    if not ok:
        return None
    return rvec, tvec, np.ones(len(o), dtype=bool), tried


def _refine_and_reselect(o, i2, K, dist_cv, w, rvec, tvec, sel, thr_px: float):
    """Weighted LM on the points `sel`, then once more on the points within `thr_px` under the
    refined pose (if that set differs, holds enough points and is not degenerate). Returns
    `(rvec, tvec, J, r, sel)` of the last refinement."""
    rvec, tvec, J, r = refine_weighted(o[sel], i2[sel], K, rvec, tvec, w[sel], dist_cv)
    proj = cv2.projectPoints(o.reshape(-1, 1, 3), rvec, tvec, K, dist_cv)[0].reshape(-1, 2)
    sel2 = np.linalg.norm(proj - i2, axis=1) < thr_px
    if sel2.sum() >= MIN_POINTS and not degeneracy(o[sel2]) and not np.array_equal(sel2, sel):
        sel = sel2
        rvec, tvec, J, r = refine_weighted(o[sel], i2[sel], K, rvec, tvec, w[sel], dist_cv)
    return rvec, tvec, J, r, sel


def _covariance(J: np.ndarray, r: np.ndarray, w: np.ndarray) -> tuple[np.ndarray | None, float]:
    """Pose covariance `(6, 6)` from the LM Jacobian and weighted residuals (None when singular)
    and the weighted RMS reprojection error (px)."""
    dof = max(1, 2 * len(w) - 6)
    sigma2 = float(r @ r) / dof
    try:
        cov = sigma2 * np.linalg.inv(J.T @ J)
    except np.linalg.LinAlgError:
        cov = None
    return cov, float(np.sqrt(float(r @ r) / max(w.sum(), 1e-9)))
