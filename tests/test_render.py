import numpy as np
import pybullet as pb

from ctrnetx.geometry import Intrinsics
from ctrnetx.render.gl_camera import (
    TINY_RENDERER_OFFSET_PX,
    gl_projection,
    gl_view,
    to_pybullet,
)
from ctrnetx.render.synthetic import BACKGROUND, SyntheticRenderer


def _best_shift(seg_masks, rects, shape):
    """Sub-pixel shift (du, dv) that best explains the rendered squares, by brute force."""
    vv, uu = np.mgrid[0 : shape[0], 0 : shape[1]]
    shifts = np.arange(-1.0, 1.0001, 0.05)
    best = {}
    for du in shifts:
        for dv in shifts:
            err = 0
            for seg, (u0, u1, v0, v1) in zip(seg_masks, rects):
                pred = (uu - du >= u0) & (uu - du < u1) & (vv - dv >= v0) & (vv - dv < v1)
                err += int((pred ^ seg).sum())
            best[(round(du, 2), round(dv, 2))] = err
    m = min(best.values())
    zero = np.array([k for k, v in best.items() if v == m])
    return zero.mean(0)  # centre of the set of shifts that explain the images equally well


def test_tiny_renderer_follows_opencv_projection():
    cid = pb.connect(pb.DIRECT)
    try:
        vs = pb.createVisualShape(pb.GEOM_BOX, halfExtents=[0.1, 0.1, 0.001], physicsClientId=cid)
        intr = Intrinsics(300.0, 310.0, 161.3, 118.7, 320, 240)
        rng = np.random.default_rng(0)
        masks, rects = [], []
        for _ in range(8):
            X, Y, Z = rng.uniform(-0.25, 0.25), rng.uniform(-0.2, 0.2), rng.uniform(0.9, 2.0)
            body = pb.createMultiBody(baseVisualShapeIndex=vs, basePosition=[X, Y, Z], physicsClientId=cid)
            out = pb.getCameraImage(320, 240, to_pybullet(gl_view(np.eye(4))), to_pybullet(gl_projection(intr, 0.05, 10, TINY_RENDERER_OFFSET_PX)), renderer=pb.ER_TINY_RENDERER, physicsClientId=cid)
            masks.append(np.asarray(out[4]).reshape(240, 320) == body)
            # projected square edges (the box is fronto-parallel, so its image is an axis-aligned rectangle)
            rects.append((300 * (X - 0.1) / Z + 161.3, 300 * (X + 0.1) / Z + 161.3, 310 * (Y - 0.1) / Z + 118.7, 310 * (Y + 0.1) / Z + 118.7))
            pb.removeBody(body, physicsClientId=cid)
        du, dv = _best_shift(masks, rects, (240, 320))
        assert abs(du) < 0.1 and abs(dv) < 0.1
    finally:
        pb.disconnect(cid)


def test_robot_segmentation_and_depth(panda):
    r = SyntheticRenderer(panda, panda.urdf.source_path)
    try:
        intr = Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)
        T = np.array([[0, -1, 0, 0], [0, 0, -1, 0.5], [1, 0, 0, 2.0], [0, 0, 0, 1.0]])  # camera on +x... looking along -x
        r.set_joints(np.array([0, -0.785, 0, -2.356, 0, 1.571, 0.785]))
        out = r.render(intr, T)
        robot = out.seg >= 0
        assert robot.sum() > 500
        assert set(np.unique(out.seg[robot])) <= set(range(len(panda.link_names)))
        assert panda.link_index("panda_link0") in out.seg
        assert np.isinf(out.depth[out.seg == BACKGROUND]).all()
        assert 1.5 < np.median(out.depth[robot]) < 2.5  # robot about 2 m in front of the camera
        r.set_link_appearance("panda_hand", hidden=True)
        assert panda.link_index("panda_hand") not in r.render(intr, T).seg
    finally:
        r.close()
