import pytest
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


def _table_scene():
    from ctrnetx.data.scenes import look_at
    from ctrnetx.render.synthetic import Rendered

    intr = Intrinsics(100.0, 100.0, 79.5, 59.5, 160, 120)
    T = look_at([1.2, 0.0, 0.5], [0.0, 0.0, 0.0])
    frame = Rendered(np.zeros((120, 160, 3), np.uint8), np.full((120, 160), BACKGROUND, np.int16), np.full((120, 160), np.inf))
    return intr, T, frame


def test_table_pixels_lie_on_the_plane_and_stay_behind_nearer_ones():
    from ctrnetx.render.synthetic import OTHER_OBJECT, Light
    from ctrnetx.render.table import Table, draw_table

    intr, T, frame = _table_scene()
    frame.seg[40:80, 60:100] = 3  # something nearer than the table
    frame.depth[40:80, 60:100] = 0.5
    table = Table(height_m=-0.01, centre_xy=(0.1, 0.0), half_size_m=0.5, yaw_rad=0.3, texture=np.full((8, 8, 3), 200, np.uint8))
    out = draw_table(table, Light(), intr, T, frame)
    on_table = out.seg == OTHER_OBJECT
    assert 0.1 < on_table.mean() < 0.9
    assert (out.seg[40:80, 60:100] == 3).all() and (out.depth[40:80, 60:100] == 0.5).all()
    vs, us = np.nonzero(on_table)
    z = out.depth[vs, us]
    p_cam = np.stack([(us - intr.cx) / intr.fx * z, (vs - intr.cy) / intr.fy * z, z], -1)
    p_base = (p_cam - T[:3, 3]) @ T[:3, :3]
    assert np.abs(p_base[:, 2] + 0.01).max() < 1e-4
    c, s = np.cos(0.3), np.sin(0.3)
    local = np.stack([c * (p_base[:, 0] - 0.1) + s * p_base[:, 1], -s * (p_base[:, 0] - 0.1) + c * p_base[:, 1]], -1)
    assert np.abs(local).max() < 0.5 + 1e-4
    assert out.rgb[on_table].mean() > 20 and (out.rgb[~on_table & (out.seg == BACKGROUND)] == 0).all()


def test_shadow_falls_away_from_the_light():
    from ctrnetx.render.synthetic import Light
    from ctrnetx.render.table import Table, shadow_on_table

    intr, T, _ = _table_scene()
    table = Table(height_m=0.0, centre_xy=(0.0, 0.0))
    cube = np.array([[x, y, z] for x in (-0.05, 0.05) for y in (-0.05, 0.05) for z in (0.25, 0.35)])
    light = Light(direction=(0.0, 1.0, 1.0))  # the light is towards +y and up: the shadow falls towards -y
    shadow = shadow_on_table(table, light, intr, T, cube, [np.arange(len(cube))])

    def pixel(p):
        c = T[:3, :3] @ np.asarray(p) + T[:3, 3]
        return int(round(intr.fy * c[1] / c[2] + intr.cy)), int(round(intr.fx * c[0] / c[2] + intr.cx))

    assert shadow[pixel([0.0, -0.3, 0.0])] == 255
    assert shadow[pixel([0.0, 0.3, 0.0])] == 0 and shadow[pixel([0.0, 0.0, 0.0])] == 0


def test_image_degradation_noise_and_contrast_keep_their_meaning():
    from ctrnetx.render.randomize import ImageConfig, degrade_image

    plain = dict(brightness=0.0, saturation=0.0, hue_deg=0.0, p_blur=0.0, p_motion_blur=0.0, p_jpeg=0.0)
    grey = np.full((120, 160, 3), 128, np.uint8)
    noisy = degrade_image(grey, np.random.default_rng(0), ImageConfig(contrast=0.0, noise_std=(8.0, 8.0), **plain)).astype(float)
    assert np.allclose((noisy - noisy.mean((0, 1))).std((0, 1)), 8.0, atol=0.4)  # every channel, in 0-255 units
    halves = np.concatenate([np.full((120, 80, 3), 64, np.uint8), np.full((120, 80, 3), 192, np.uint8)], 1)
    for seed in range(5):
        out = degrade_image(halves, np.random.default_rng(seed), ImageConfig(contrast=0.5, noise_std=(0.0, 0.0), **plain)).astype(float)
        dark, light = out[:, :80].mean(), out[:, 80:].mean()
        assert abs((dark + light) / 2 - 128) < 8  # contrast turns about the mean (white balance moves it a little)
        assert 0.5 * 128 - 8 < light - dark < 1.5 * 128 + 8


def test_long_captions_wrap_inside_small_frames():
    import cv2

    from ctrnetx.render.draw import fit_label_lines, put_label

    text = "episode_00000/000123.png: 18/27 keypoints used; parts seen: base arm end_effector"
    lines = fit_label_lines(text, 312, 0.35)
    assert len(lines) >= 2 and " ".join(lines) == text
    assert all(cv2.getTextSize(ln, cv2.FONT_HERSHEY_SIMPLEX, 0.35, 1)[0][0] <= 312 for ln in lines)
    img = np.full((240, 320, 3), 200, np.uint8)
    out = put_label(img, text)
    assert out[200:].mean() == 200  # below the caption band, untouched
    assert out[:20].mean() < 150  # the band is darkened behind the text


def test_missing_scikit_image_is_an_error_not_a_silent_change(monkeypatch):
    import builtins

    from ctrnetx.errors import InputError
    from ctrnetx.render.randomize import builtin_photos

    assert len(builtin_photos()) > 5
    real_import = builtins.__import__

    def no_skimage(name, *args, **kwargs):
        if name == "skimage":
            raise ImportError("no skimage")
        return real_import(name, *args, **kwargs)

    monkeypatch.setattr(builtins, "__import__", no_skimage)
    with pytest.raises(InputError, match="scikit-image"):
        builtin_photos()


def test_supersampled_render_matches_the_plain_one_with_soft_outlines(panda):
    import cv2

    from ctrnetx.render.synthetic import RenderSettings, composite

    intr = Intrinsics(300.0, 300.0, 159.5, 119.5, 320, 240)
    T = np.array([[0, -1, 0, 0], [0, 0, -1, 0.5], [1, 0, 0, 2.0], [0, 0, 0, 1.0]])
    q = np.array([0, -0.785, 0, -2.356, 0, 1.571, 0.785])
    outs = {}
    for f in (1, 3):
        r = SyntheticRenderer(panda, panda.urdf.source_path, RenderSettings(supersample=f))
        try:
            r.set_joints(q)
            outs[f] = r.render(intr, T)
        finally:
            r.close()
    plain, fine = outs[1], outs[3]
    assert plain.coverage is None and fine.rgb.shape == plain.rgb.shape and fine.seg.shape == plain.seg.shape
    hard = (plain.seg >= 0).astype(np.float32)
    cov = fine.coverage
    # the same robot, in the same place: area within 2 %, centroid within a fifth of a pixel
    assert abs(cov.sum() / hard.sum() - 1) < 0.02
    vv, uu = np.mgrid[0:240, 0:320]
    for grid in (uu, vv):
        assert abs((grid * cov).sum() / cov.sum() - (grid * hard).sum() / hard.sum()) < 0.2
    # fractional coverage only on the outline of the plain silhouette
    soft = (cov > 0.05) & (cov < 0.95)
    assert soft.sum() > 100
    edge = cv2.dilate(hard.astype(np.uint8), np.ones((3, 3), np.uint8)) != cv2.erode(hard.astype(np.uint8), np.ones((3, 3), np.uint8))
    assert edge[soft].mean() > 0.97
    # blending: the background where nothing was hit, the robot's colour where it covers the pixel
    bg = np.full((240, 320, 3), 37, np.uint8)
    out = composite(fine, bg)
    assert (out.rgb[cov == 0] == 37).all()
    assert (out.rgb[cov == 1] == fine.rgb[cov == 1]).all()
    assert np.isinf(fine.depth[cov == 0]).all() and np.isfinite(fine.depth[fine.seg >= 0]).all()


def _sphere(n_lat: int = 24, n_lon: int = 48) -> tuple[np.ndarray, np.ndarray]:
    """A closed UV sphere of radius 0.1: shared vertices, outward triangles."""
    lat = np.linspace(0, np.pi, n_lat + 1)[1:-1]
    lon = np.linspace(0, 2 * np.pi, n_lon, endpoint=False)
    ring = np.stack([np.outer(np.sin(lat), np.cos(lon)), np.outer(np.sin(lat), np.sin(lon)), np.repeat(np.cos(lat)[:, None], n_lon, 1)], -1).reshape(-1, 3)
    v = 0.1 * np.vstack([[0, 0, 1], ring, [0, 0, -1]])
    idx = lambda i, j: 1 + i * n_lon + j % n_lon  # noqa: E731
    f = [[0, idx(0, j), idx(0, j + 1)] for j in range(n_lon)]
    for i in range(n_lat - 2):
        for j in range(n_lon):
            f += [[idx(i, j), idx(i + 1, j), idx(i + 1, j + 1)], [idx(i, j), idx(i + 1, j + 1), idx(i, j + 1)]]
    last = len(v) - 1
    f += [[last, idx(n_lat - 2, j + 1), idx(n_lat - 2, j)] for j in range(n_lon)]
    return v, np.asarray(f)


def _area(v: np.ndarray, f: np.ndarray) -> float:
    t = v[f]
    return float(0.5 * np.linalg.norm(np.cross(t[:, 1] - t[:, 0], t[:, 2] - t[:, 0]), axis=1).sum())


def test_a_mesh_stored_triangle_by_triangle_keeps_its_surface_when_simplified(tmp_path):
    """Exports that repeat each vertex for every face (a triangle soup) are welded before the
    simplification: the simplified mesh still covers the sphere, where simplifying the soup as it
    is would leave a tenth of the surface."""
    from ctrnetx.render.mesh_cache import decimate_obj, weld_vertices
    from ctrnetx.robot.mesh import load_mesh

    v, f = _sphere()
    soup_v = v[f].reshape(-1, 3)
    soup_f = np.arange(len(soup_v)).reshape(-1, 3)
    welded_v, welded_f = weld_vertices(soup_v, soup_f)
    assert len(welded_v) == len(v) and len(welded_f) == len(f)
    assert weld_vertices(v, f)[0] is v  # nothing to merge: unchanged
    seam_v = np.vstack([v, v[:2]])  # two repeats along a seam: left as they are
    seam_f = np.vstack([f, [[len(v), len(v) + 1, 5]]])
    assert weld_vertices(seam_v, seam_f)[0] is seam_v
    src = tmp_path / "soup.obj"
    src.write_text("".join(f"v {a} {b} {c}\n" for a, b, c in soup_v) + "".join(f"f {a} {b} {c}\n" for a, b, c in soup_f + 1))
    written = decimate_obj(str(src), str(tmp_path / "small.obj"), max_faces=len(f) // 10)
    assert written <= len(f) // 5
    sv, sf = load_mesh(str(tmp_path / "small.obj"))
    assert _area(sv, sf) > 0.9 * _area(v, f)
