import cv2
import numpy as np

from ctrnetx.geometry.pnp import solve_pnp

K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])


def _scene(n=30, seed=0):
    rng = np.random.default_rng(seed)
    obj = rng.uniform(-0.3, 0.3, (n, 3))
    T = np.eye(4)
    T[:3, :3] = cv2.Rodrigues(np.array([0.3, -0.2, 0.1]))[0]
    T[:3, 3] = [0.1, -0.05, 1.5]
    p = obj @ T[:3, :3].T + T[:3, 3]
    uv = p[:, :2] / p[:, 2:] * 500 + [320, 240]
    return obj, uv, T, rng


def test_recovers_pose_noise_free():
    obj, uv, T, _ = _scene()
    r = solve_pnp(obj, uv, K)
    assert r.ok and np.abs(r.T_cam_obj - T).max() < 1e-6
    assert r.rmse_px < 1e-4 and r.inliers.all()


def test_ransac_rejects_outliers():
    obj, uv, T, rng = _scene(40)
    noisy = uv + rng.normal(0, 0.3, uv.shape)
    noisy[:8] += rng.choice([-1, 1], (8, 2)) * rng.uniform(40, 80, (8, 2))
    r = solve_pnp(obj, noisy, K, reprojection_threshold_px=5.0)
    assert r.ok
    assert not r.inliers[:8].any() and r.inliers[8:].all()
    assert np.linalg.norm(r.T_cam_obj[:3, 3] - T[:3, 3]) < 0.01
    assert 0 < r.std_translation_m() < 0.02


def test_weights_downweight_bad_points():
    obj, uv, T, rng = _scene(12)
    bad = uv.copy()
    bad[0] += 4.0  # small error, within the RANSAC threshold
    w = np.ones(12)
    w[0] = 1e-4
    r_w = solve_pnp(obj, bad, K, weights=w, ransac=False)
    r_u = solve_pnp(obj, bad, K, ransac=False)
    assert np.linalg.norm(r_w.T_cam_obj[:3, 3] - T[:3, 3]) < np.linalg.norm(r_u.T_cam_obj[:3, 3] - T[:3, 3])


def test_too_few_and_degenerate_points():
    obj, uv, _, _ = _scene()
    r = solve_pnp(obj[:3], uv[:3], K)
    assert not r.ok and "at least 4" in r.reason
    line = np.stack([np.linspace(0, 1, 6), np.zeros(6), np.zeros(6)], 1)
    r = solve_pnp(line, uv[:6], K)
    assert not r.ok and "collinear" in r.reason
    nan = uv.copy()
    nan[:27] = np.nan
    assert "only 3" in solve_pnp(obj, nan, K).reason


def test_gauss_newton_pnp_converges_and_is_differentiable():
    import torch

    from ctrnetx.geometry.pnp_torch import gauss_newton_pnp

    obj, uv, T, _ = _scene(8)
    P3 = torch.tensor(obj)[None]
    P2 = torch.tensor(uv)[None]
    Kt = torch.tensor(K)[None]
    T_true = torch.tensor(T)[None]
    noise = torch.eye(4, dtype=torch.float64)[None].clone()
    noise[0, :3, 3] = torch.tensor([0.02, -0.01, 0.05])
    out = gauss_newton_pnp(P3, P2, torch.ones(1, 8, dtype=torch.float64), Kt, noise @ T_true)
    assert torch.allclose(out, T_true, atol=1e-8)
    # gradients w.r.t. the 2D points and the weights through the unrolled steps
    P2g = (P2 + 0.5 * torch.randn(P2.shape, dtype=torch.float64, generator=torch.Generator().manual_seed(0))).requires_grad_(True)  # noisy: weights matter
    Wg = torch.ones(1, 8, dtype=torch.float64, requires_grad=True)

    def f(p2, w):
        return gauss_newton_pnp(P3, p2, w, Kt, T_true, iterations=3)[..., :3, 3]

    assert torch.autograd.gradcheck(f, (P2g, Wg), eps=1e-6, atol=1e-5)


def test_solve_pnp_names_the_bad_argument():
    import pytest

    from ctrnetx.geometry.pnp import solve_pnp

    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    obj = np.random.default_rng(0).uniform(-0.2, 0.2, (10, 3)) + [0, 0, 1]
    img = np.zeros((10, 2))
    with pytest.raises(ValueError, match="image_points must be numbers"):
        solve_pnp(obj, np.array([[None, 1]] * 10, dtype=object), K)
    with pytest.raises(ValueError, match="K must be a finite 3x3"):
        solve_pnp(obj, img, np.eye(4))
    with pytest.raises(ValueError, match="object_points must have shape"):
        solve_pnp(obj[:, :2], img, K)
    with pytest.raises(ValueError, match="10 points but image_points has 9"):
        solve_pnp(obj, img[:9], K)


def test_ransac_failure_is_flagged():
    from ctrnetx.geometry.pnp import solve_pnp

    rng = np.random.default_rng(1)
    K = np.array([[500.0, 0, 320], [0, 500, 240], [0, 0, 1]])
    obj = rng.uniform(-0.2, 0.2, (12, 3)) + [0, 0, 1]
    c = obj
    img = np.stack([500 * c[:, 0] / c[:, 2] + 320, 500 * c[:, 1] / c[:, 2] + 240], 1)
    good = solve_pnp(obj, img, K, reprojection_threshold_px=2.0)
    assert good.ok and good.extras["ransac_fallback"] is False
    noisy = solve_pnp(obj, img + rng.normal(0, 40, img.shape), K, reprojection_threshold_px=0.01)
    assert noisy.extras.get("ransac_fallback") is True or not noisy.ok


def test_points_repeated_in_clusters_give_a_reason_not_an_opencv_assertion():
    """Three distinct points, each seen in seven frames (a link's keypoints in one joint
    configuration, pulled onto its centroid): OpenCV's SQPnP asserts on such a set; solve_pnp
    answers with a reason instead."""
    rng = np.random.default_rng(0)
    obj = np.tile(np.array([[-0.0328, -0.0091, 0.0472], [-0.0258, 0.0067, 0.0475], [-0.0228, -0.004, 0.0493]]), (7, 1))
    p = obj + [0, 0, 1.0]
    uv = p[:, :2] / p[:, 2:] * 500 + [320, 240] + rng.normal(0, 2, (21, 2))
    for ransac in (True, False):
        r = solve_pnp(obj, uv, K, ransac=ransac, reprojection_threshold_px=16.0)
        assert not r.ok and r.reason
