"""Differentiable silhouettes against pybullet, gradients against finite differences, and
recovering a perturbed pose by matching silhouettes."""

import numpy as np
import pytest
import torch

from ctrnetx.geometry import Intrinsics
from ctrnetx.geometry.se3 import (
    axis_angle_to_matrix,
    make_transform,
    rotation_angle_deg,
)
from ctrnetx.render.silhouette import (
    RobotMeshes,
    SilhouetteSettings,
    render_silhouette,
    soft_silhouette,
)
from ctrnetx.render.synthetic import RenderSettings, SyntheticRenderer

Q = np.array([[0.2, -0.6, 0.1, -2.2, 0.1, 1.7, 0.6]])
T_CAM_BASE = np.array([[0, -1, 0, 0.05], [0, 0, -1, 0.45], [1, 0, 0, 1.8], [0, 0, 0, 1.0]])


@pytest.fixture(scope="module")
def meshes(panda):
    return RobotMeshes(panda, SilhouetteSettings())


def test_matches_pybullet_full_meshes(panda, meshes):
    intr = Intrinsics(150.0, 150.0, 79.5, 59.5, 160, 120)
    r = SyntheticRenderer(panda, panda.urdf.source_path, RenderSettings(max_faces_per_mesh=0))
    try:
        r.set_joints(Q[0])
        ref = r.render(intr, T_CAM_BASE, rgb=False).seg >= 0
    finally:
        r.close()
    sil = render_silhouette(panda, meshes, torch.tensor(Q), torch.tensor(T_CAM_BASE), intr.K_tensor(torch.float64), 120, 160)[0].numpy() > 0.5
    iou = (sil & ref).sum() / (sil | ref).sum()
    assert ref.sum() > 300 and iou >= 0.95


def test_gradient_matches_finite_differences():
    # one triangle, soft edges: d(sum of mask)/d(vertex x) by autograd and by central differences
    v = torch.tensor([[[-0.1, -0.1, 1.0], [0.15, -0.05, 1.0], [0.0, 0.12, 1.0]]], dtype=torch.float64, requires_grad=True)
    f = torch.tensor([[0, 1, 2]])
    K = torch.tensor([[40.0, 0, 15.5], [0, 40.0, 15.5], [0, 0, 1]], dtype=torch.float64)
    s = SilhouetteSettings(tau_px=1.5)
    soft_silhouette(v, f, K, 32, 32, s).sum().backward()
    g = v.grad.clone()
    eps = 1e-5
    for i, j in [(0, 0), (1, 1), (2, 0), (2, 2)]:
        vp, vm = v.detach().clone(), v.detach().clone()
        vp[0, i, j] += eps
        vm[0, i, j] -= eps
        fd = (soft_silhouette(vp, f, K, 32, 32, s).sum() - soft_silhouette(vm, f, K, 32, 32, s).sum()) / (2 * eps)
        assert abs(fd.item() - g[0, i, j].item()) < 1e-3 * max(1.0, abs(fd.item()))


def test_recovers_a_perturbed_pose(panda, meshes):
    intr = Intrinsics(75.0, 75.0, 39.5, 29.5, 80, 60)
    K = intr.K_tensor(torch.float32)
    q = torch.tensor(Q, dtype=torch.float32)
    T_true = torch.tensor(T_CAM_BASE, dtype=torch.float32)
    with torch.no_grad():
        target = render_silhouette(panda, meshes, q, T_true, K, 60, 80)
    D = make_transform(axis_angle_to_matrix(torch.tensor([0.03, -0.04, 0.02])), torch.tensor([0.03, -0.02, 0.03]))
    T0 = D @ T_true
    delta = torch.zeros(6, requires_grad=True)
    opt = torch.optim.Adam([delta], lr=5e-3)
    for _ in range(30):
        T = make_transform(axis_angle_to_matrix(delta[:3]), delta[3:]) @ T0
        loss = ((render_silhouette(panda, meshes, q, T, K, 60, 80) - target) ** 2).mean()
        opt.zero_grad()
        loss.backward()
        opt.step()
    T = (make_transform(axis_angle_to_matrix(delta[:3]), delta[3:]) @ T0).detach()
    err0 = (T0[:3, 3] - T_true[:3, 3]).norm().item()
    err = (T[:3, 3] - T_true[:3, 3]).norm().item()
    assert err < 0.5 * err0
    assert rotation_angle_deg(T[:3, :3], T_true[:3, :3]).item() < rotation_angle_deg(T0[:3, :3], T_true[:3, :3]).item()


def test_tool_zone_covers_the_flange_and_the_loss_ignores_extra_mask_there(panda):
    import torch

    from ctrnetx.data.scenes import look_at
    from ctrnetx.render.silhouette import arm_links, silhouette_loss, tool_zone

    assert not set(arm_links(panda)) & set(panda.tool_links) and "panda_link7" in arm_links(panda)
    q = torch.as_tensor(panda.default_home(), dtype=torch.float64)[None]
    T = torch.tensor(look_at([1.6, 0.0, 0.6], [0.0, 0.0, 0.4]))
    K = torch.tensor([[100.0, 0, 80], [0, 100.0, 60], [0, 0, 1]], dtype=torch.float64)
    zone = tool_zone(panda, q, T, K, 120, 160)
    flange = (T @ panda.forward_kinematics(q)[0, panda.link_index(panda.flange_link)])[:3, 3]
    u, v = int(round(float(100 * flange[0] / flange[2] + 80))), int(round(float(100 * flange[1] / flange[2] + 60)))
    assert zone[0, v, u] and 0 < zone.sum() < 0.5 * zone.numel()
    sil = torch.zeros(1, 120, 160)
    target = torch.zeros(1, 120, 160)
    target[zone] = 1.0  # an unknown tool in the mask: no penalty in the zone
    assert silhouette_loss(sil, target, zone).item() == 0.0 and silhouette_loss(sil, target).item() > 0
    sil[zone] = 1.0
    target[:] = 0.0  # silhouette where the mask has nothing: penalised everywhere
    assert silhouette_loss(sil, target, zone).item() > 0


def _grid_square(n: int) -> tuple[torch.Tensor, torch.Tensor]:
    """A square 0.3 m wide at 1 m depth cut into 2 n^2 triangles (shared vertices)."""
    g = torch.linspace(-0.15, 0.15, n + 1, dtype=torch.float64)
    yy, xx = torch.meshgrid(g, g, indexing="ij")
    v = torch.stack([xx.ravel(), yy.ravel(), torch.ones((n + 1) ** 2, dtype=torch.float64)], -1)[None]
    idx = torch.arange((n + 1) ** 2).view(n + 1, n + 1)
    a, b, c, d = idx[:-1, :-1].ravel(), idx[:-1, 1:].ravel(), idx[1:, 1:].ravel(), idx[1:, :-1].ravel()
    faces = torch.cat([torch.stack([a, b, c], -1), torch.stack([a, c, d], -1)])
    return v, faces


def test_small_triangles_give_the_same_mask_as_large_ones():
    # the mask is a property of the shape, not of its tessellation: a square of 2 triangles and the
    # same square of 800 (each about 1 px) render alike, and its interior is fully covered
    K = torch.tensor([[60.0, 0, 23.5], [0, 60.0, 23.5], [0, 0, 1]], dtype=torch.float64)
    v2, f2 = _grid_square(1)
    v800, f800 = _grid_square(20)
    coarse = soft_silhouette(v2, f2, K, 48, 48)
    fine = soft_silhouette(v800, f800, K, 48, 48)
    assert (coarse - fine).abs().max().item() < 1e-6
    assert fine[0, 19:29, 19:29].min().item() == 1.0  # over 5 tau from the outline


def test_robot_interior_is_covered(panda, meshes):
    # pixels over 5 tau (3.5 px) inside the outline read 1, however small the triangles
    intr = Intrinsics(150.0, 150.0, 79.5, 59.5, 160, 120)
    sil = render_silhouette(panda, meshes, torch.tensor(Q), torch.tensor(T_CAM_BASE), intr.K_tensor(torch.float64), 120, 160)[0]
    off = (sil <= 0.5).float()[None, None]
    deep = torch.nn.functional.max_pool2d(off, 9, stride=1, padding=4)[0, 0] == 0  # 4 px from any pixel off the robot
    assert deep.sum() > 100
    assert sil[deep].min().item() > 0.99


def test_refinement_recovers_a_pose_from_masks_and_the_keypoint_term_holds_a_pose(panda, meshes):
    from ctrnetx.pipeline.refine import RefineConfig, keypoint_term, refine_pose

    intr = Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)  # masks at a quarter of the image
    q = np.repeat(Q, 3, 0) + np.array([[0.0], [0.3], [-0.3]])
    with torch.no_grad():
        masks = render_silhouette(panda, meshes, torch.tensor(q), torch.tensor(T_CAM_BASE), torch.tensor(intr.resized(80, 60).K), 60, 80).numpy()
    D = make_transform(axis_angle_to_matrix(torch.tensor([0.02, -0.03, 0.02], dtype=torch.float64)), torch.tensor([0.04, -0.03, 0.05], dtype=torch.float64)).numpy()
    T0 = D @ T_CAM_BASE
    T, rec = refine_pose(panda, T0, q, masks, intr, RefineConfig(iterations=60), meshes)
    err0 = np.linalg.norm(T0[:3, 3] - T_CAM_BASE[:3, 3])
    assert np.linalg.norm(T[:3, 3] - T_CAM_BASE[:3, 3]) < 0.5 * err0
    assert rec["soft_iou_after"] > rec["soft_iou_before"]
    # the keypoint term is zero where the detections agree with the pose and grows away from it
    kp3d = panda.keypoints(torch.tensor(q), "dream").reshape(-1, 3).float()
    Tt = torch.tensor(T_CAM_BASE, dtype=torch.float32)
    p = kp3d @ Tt[:3, :3].T + Tt[:3, 3]
    K = torch.tensor(intr.K, dtype=torch.float32)
    uv = torch.stack([K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]], -1)
    w = torch.ones(len(uv))
    assert keypoint_term(Tt, kp3d, uv, w, K, 4.0).item() < 1e-6
    assert keypoint_term(torch.tensor(T0, dtype=torch.float32), kp3d, uv, w, K, 4.0).item() > 1.0
