import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from ctrnetx.errors import InputError
from ctrnetx.geometry import (
    Intrinsics,
    axis_angle_to_matrix,
    compose,
    inverse,
    make_transform,
    matrix_to_axis_angle,
    matrix_to_quaternion,
    project_points,
    quaternion_to_matrix,
    rotation_angle_deg,
    transform_points,
    unproject_points,
)

finite = st.floats(-3.0, 3.0, allow_nan=False)
vec3 = st.tuples(finite, finite, finite)


def rotvec_strategy(max_angle=3.1):
    return st.tuples(vec3, st.floats(0.0, max_angle)).map(
        lambda a: (np.array(a[0]) / (np.linalg.norm(a[0]) + 1e-12)) * a[1] if np.linalg.norm(a[0]) > 1e-3 else np.zeros(3)
    )


@settings(max_examples=200, deadline=None)
@given(rotvec_strategy())
def test_axis_angle_round_trip(rv):
    r = torch.tensor(rv, dtype=torch.float64)
    R = axis_angle_to_matrix(r)
    assert torch.allclose(R @ R.T, torch.eye(3, dtype=torch.float64), atol=1e-10)
    assert torch.det(R) == pytest.approx(1.0, abs=1e-10)
    assert torch.allclose(axis_angle_to_matrix(matrix_to_axis_angle(R)), R, atol=1e-8)


@settings(max_examples=200, deadline=None)
@given(st.tuples(finite, finite, finite, finite).filter(lambda q: np.linalg.norm(q) > 1e-2))
def test_quaternion_round_trip(q):
    q = torch.tensor(q, dtype=torch.float64)
    q = q / q.norm()
    q = q if q[0] >= 0 else -q
    R = quaternion_to_matrix(q)
    q2 = matrix_to_quaternion(R)
    assert torch.allclose(q2, q, atol=1e-8) or (abs(q[0]) < 1e-6 and torch.allclose(q2, -q, atol=1e-8))


@settings(max_examples=100, deadline=None)
@given(rotvec_strategy(), vec3, st.lists(vec3, min_size=1, max_size=5))
def test_inverse_and_transform_round_trip(rv, t, pts):
    T = make_transform(axis_angle_to_matrix(torch.tensor(rv)), torch.tensor(t, dtype=torch.float64))
    p = torch.tensor(pts, dtype=torch.float64)
    assert torch.allclose(transform_points(inverse(T), transform_points(T, p)), p, atol=1e-9)
    assert torch.allclose(compose(T, inverse(T)), torch.eye(4, dtype=torch.float64), atol=1e-9)


def test_compose_follows_frame_convention():
    T_a_b = make_transform(axis_angle_to_matrix(torch.tensor([0.0, 0.0, np.pi / 2])), torch.tensor([1.0, 0.0, 0.0]))
    T_b_c = make_transform(torch.eye(3), torch.tensor([0.0, 2.0, 0.0]))
    p_c = torch.zeros(1, 3)
    p_a = transform_points(compose(T_a_b, T_b_c), p_c)
    # origin of c is (0,2,0) in b; b is rotated +90 deg about z and shifted by x=1 in a -> (-2+1, 0, 0)
    assert torch.allclose(p_a, torch.tensor([[-1.0, 0.0, 0.0]]), atol=1e-6)


def test_rotation_angle():
    R = axis_angle_to_matrix(torch.tensor([0.0, 0.3, 0.0], dtype=torch.float64))
    assert rotation_angle_deg(torch.eye(3, dtype=torch.float64), R).item() == pytest.approx(np.degrees(0.3), abs=1e-6)


def test_axis_angle_gradcheck():
    r = torch.tensor([0.2, -0.4, 0.1], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(axis_angle_to_matrix, (r,))
    r0 = torch.tensor([1e-6, 0.0, 0.0], dtype=torch.float64, requires_grad=True)
    assert torch.autograd.gradcheck(axis_angle_to_matrix, (r0,))


@settings(max_examples=100, deadline=None)
@given(st.floats(-0.5, 0.5), st.floats(-0.5, 0.5), st.floats(0.2, 5.0))
def test_project_unproject_round_trip(x, y, z):
    K = Intrinsics(600.0, 610.0, 319.5, 239.5, 640, 480).K_tensor(torch.float64)
    p = torch.tensor([[x, y, z]], dtype=torch.float64)
    uv = project_points(p, K)
    assert torch.allclose(unproject_points(uv, p[:, 2], K), p, atol=1e-9)


def test_projection_of_optical_axis_is_principal_point():
    intr = Intrinsics(500.0, 500.0, 300.0, 200.0, 640, 480)
    uv = project_points(torch.tensor([[0.0, 0.0, 2.0]]), intr.K_tensor())
    assert uv.tolist() == [[300.0, 200.0]]


@settings(max_examples=100, deadline=None)
@given(st.floats(0.2, 3.0), st.floats(-0.4, 0.4), st.floats(-0.3, 0.3))
def test_scaling_keeps_projection_consistent(s, x, y):
    intr = Intrinsics(500.0, 520.0, 311.0, 245.0, 640, 480)
    p = torch.tensor([[x, y, 1.5]], dtype=torch.float64)
    uv = project_points(p, intr.K_tensor(torch.float64))
    uv_s = project_points(p, intr.scaled(s).K_tensor(torch.float64))
    # pixel centres: u' + 0.5 = s (u + 0.5)
    assert torch.allclose(uv_s + 0.5, s * (uv + 0.5), atol=1e-9)


def test_crop_shifts_principal_point():
    intr = Intrinsics(500.0, 500.0, 320.0, 240.0, 640, 480)
    c = intr.cropped(100, 50, 200, 100)
    assert (c.cx, c.cy, c.width, c.height) == (220.0, 190.0, 200, 100)
    r = intr.resized(320, 240)
    assert r.width == 320 and r.fx == 250.0 and r.cx == pytest.approx(159.75)


def test_intrinsics_reject_bad_values():
    with pytest.raises(InputError, match="NaN"):
        Intrinsics(float("nan"), 1.0, 0.0, 0.0, 10, 10)
    with pytest.raises(InputError, match="positive"):
        Intrinsics(-1.0, 1.0, 0.0, 0.0, 10, 10)
    with pytest.raises(InputError, match="3x3"):
        Intrinsics.from_K([[1, 0], [0, 1]], 10, 10)


def test_project_with_depth_applies_the_lens_like_opencv():
    import cv2

    from ctrnetx.geometry.intrinsics import project_with_depth

    rng = np.random.default_rng(0)
    K = np.array([[300.0, 0, 160], [0, 310, 120], [0, 0, 1]])
    T = np.eye(4)
    T[:3, 3] = [0.05, -0.02, 1.0]
    p = rng.uniform(-0.3, 0.3, (4, 5, 3))
    dist = np.array([-0.2, 0.05, 0.001, -0.002, 0.01])
    uv, z = project_with_depth(T, K, p, dist)
    ref = cv2.projectPoints(p.reshape(-1, 1, 3), np.zeros(3), T[:3, 3], K, dist)[0].reshape(4, 5, 2)
    assert uv.shape == (4, 5, 2) and np.allclose(uv, ref, atol=1e-9)
    assert np.allclose(z, p[..., 2] + 1.0)
    plain, _ = project_with_depth(T, K, p)
    assert np.abs(plain - uv).max() > 1.0  # the lens moves points by pixels here
