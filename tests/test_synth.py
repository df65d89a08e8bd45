"""Synthetic data engine, checked with independent code: stored labels against FK + projection."""

import json
import os

import numpy as np
import pytest
import torch

from ctrnetx.data.io import read_mask
from ctrnetx.data.synth_writer import (
    SynthJob,
    config_from_options,
    frame_paths,
    generate,
)


def _project(T, K, p):
    c = p @ T[:3, :3].T + T[:3, 3]
    return np.stack([K[0, 0] * c[:, 0] / c[:, 2] + K[0, 2], K[1, 1] * c[:, 1] / c[:, 2] + K[1, 2]], -1), c[:, 2]


@pytest.fixture(scope="module")
def partial_set(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("synth") / "partial")
    cfg = config_from_options("partial", 160, 120, 5)
    generate(SynthJob(out, 12, seed=3, workers=1), cfg, progress=False)
    return out, cfg


def _pybullet_keypoints(panda, q, set_name):
    """Keypoints `(K, 3)` in the base frame from pybullet's own forward kinematics of the URDF
    (link frame poses), independent of `Robot.forward_kinematics`."""
    import pybullet as pb
    from scipy.spatial.transform import Rotation

    c = pb.connect(pb.DIRECT)
    try:
        body = pb.loadURDF(panda.urdf.source_path, useFixedBase=True, physicsClientId=c)
        info = [pb.getJointInfo(body, j, physicsClientId=c) for j in range(pb.getNumJoints(body, physicsClientId=c))]
        joint_index = {i[1].decode(): i[0] for i in info}
        link_index = {i[12].decode(): i[0] for i in info}
        for name, value in zip(panda.joint_names, q):
            pb.resetJointState(body, joint_index[name], float(value), physicsClientId=c)
        kps = panda.keypoint_set(set_name)
        pts = []
        for link, offset in zip(kps.links, kps.offsets):
            if link in link_index:
                state = pb.getLinkState(body, link_index[link], computeForwardKinematics=True, physicsClientId=c)
                pos, R = np.array(state[4]), Rotation.from_quat(state[5]).as_matrix()
            else:  # the root link: the base frame itself
                pos, R = np.zeros(3), np.eye(3)
            pts.append(pos + R @ offset)
        return np.array(pts)
    finally:
        pb.disconnect(c)


def test_keypoint_labels_match_fk_projection(partial_set, panda):
    out, _ = partial_set
    checked = 0
    for i in range(12):
        with open(frame_paths(out, i)[2]) as f:
            meta = json.load(f)
        K, T = np.array(meta["K"]), np.array(meta["T_cam_base"])
        for set_name in ("ctrnetx", "dream"):
            pts = _pybullet_keypoints(panda, meta["joints"], set_name)
            uv, z = _project(T, K, pts)
            kp = meta["keypoints"][set_name]
            in_frame = np.asarray(kp["in_frame"])
            assert np.allclose(np.asarray(kp["uv"])[in_frame], uv[in_frame], atol=2e-3)  # pybullet computes in float32
            expect_in = (z > 0) & (uv[:, 0] >= -0.5) & (uv[:, 0] < 159.5) & (uv[:, 1] >= -0.5) & (uv[:, 1] < 119.5)
            assert (in_frame == expect_in).all()
            assert not np.asarray(kp["occluded"])[~in_frame].any()
            checked += int(in_frame.sum())
    assert checked > 0


def test_visible_keypoints_lie_on_the_robot_mask(partial_set):
    out, _ = partial_set
    on, total = 0, 0
    for i in range(12):
        img_p, seg_p, meta_p = frame_paths(out, i)
        with open(meta_p) as f:
            meta = json.load(f)
        seg = read_mask(seg_p)
        kp = meta["keypoints"]["ctrnetx"]
        for (u, v), inside, occ in zip(kp["uv"], kp["in_frame"], kp["occluded"]):
            if inside and not occ:
                total += 1
                r, c = int(np.clip(round(v), 0, 119)), int(np.clip(round(u), 0, 159))
                win = seg[max(0, r - 1) : r + 2, max(0, c - 1) : c + 2]
                on += bool(((win > 0) & (win < 255)).any())
    assert total > 0 and on / total > 0.9


def test_part_labels_agree_with_segmentation(partial_set, panda):
    out, cfg = partial_set
    for i in range(12):
        _, seg_p, meta_p = frame_paths(out, i)
        with open(meta_p) as f:
            meta = json.load(f)
        seg = read_mask(seg_p).astype(int) - 1
        for part, links in panda.parts.items():
            px = int(np.isin(seg, [panda.link_index(ln) for ln in links]).sum())
            lab = meta["parts"][part]
            assert lab["visible_px"] == px
            if lab["visible"]:
                assert px > 0 and lab["fraction"] >= cfg.labels.part_min_fraction
            assert 0.0 <= lab["fraction"] <= 1.0


def test_resume_regenerates_identically(partial_set):
    out, cfg = partial_set
    img_p, seg_p, meta_p = frame_paths(out, 5)
    with open(meta_p) as f:
        before = f.read()
    img_before = open(img_p, "rb").read()
    os.remove(meta_p)
    generate(SynthJob(out, 12, seed=3, workers=1), cfg, progress=False)
    with open(meta_p) as f:
        assert f.read() == before
    assert open(img_p, "rb").read() == img_before


def test_other_settings_in_same_folder_are_refused(partial_set):
    from ctrnetx.errors import InputError

    out, _ = partial_set
    with pytest.raises(InputError, match="other settings"):
        generate(SynthJob(out, 12, seed=4, workers=1), config_from_options("partial", 160, 120, 5), progress=False)


def test_a_set_made_before_a_setting_existed_resumes_and_other_values_are_refused(tmp_path):
    import json

    from ctrnetx.errors import InputError

    out = str(tmp_path / "old")
    cfg = config_from_options("full", 96, 72, 5)
    generate(SynthJob(out, 2, seed=3, workers=1), cfg, progress=False)
    with open(os.path.join(out, "dataset.json")) as f:
        manifest = json.load(f)
    del manifest["config"]["render"]["supersample"]  # as written before the setting was added
    with open(os.path.join(out, "dataset.json"), "w") as f:
        json.dump(manifest, f)
    generate(SynthJob(out, 3, seed=3, workers=1), cfg, progress=False)  # its default: the same data
    assert os.path.exists(frame_paths(out, 2)[0])
    cfg.render.supersample = 2
    with pytest.raises(InputError, match="other settings"):
        generate(SynthJob(out, 4, seed=3, workers=1), cfg, progress=False)


def test_episode_is_a_canonical_episode(tmp_path, panda):
    from ctrnetx.data.episode import load_episode

    out = str(tmp_path / "ep")
    generate(SynthJob(out, 1, seed=5, workers=1), config_from_options("episode", 160, 120, 6), progress=False)
    ep_dir = os.path.join(out, "episodes", "episode_00000")
    ep = load_episode(ep_dir, panda.joint_names)
    assert len(ep) == 6 and ep.joints.shape == (6, 7)
    lim = panda.joint_limits
    assert (ep.joints >= lim[:, 0] - 1e-9).all() and (ep.joints <= lim[:, 1] + 1e-9).all()
    with open(os.path.join(ep_dir, "ground_truth.json")) as f:
        gt = json.load(f)
    assert len(gt["frames"]) == 6 and np.asarray(gt["T_cam_base"]).shape == (4, 4)
    assert not any(n.endswith(".tmp") for n in os.listdir(os.path.join(out, "episodes")))


def test_derived_labels_of_a_stored_set_agree_with_the_stored_ones(partial_set, panda):
    """Derived labels (no depth: back-facing surface points plus the segmentation) agree with the
    generator's depth test on most in-frame keypoints, and far better than the segmentation alone
    (`back_facing_cos` above 1 turns the back-face test off)."""
    from ctrnetx.data.relabel import derive_keypoint_labels

    out, _ = partial_set
    agree = {0.2: 0, 2.0: 0}
    total = 0
    for i in range(12):
        _, seg_p, meta_p = frame_paths(out, i)
        with open(meta_p) as f:
            meta = json.load(f)
        kp = meta["keypoints"]["ctrnetx"]
        inside = np.asarray(kp["in_frame"])
        vis_stored = inside & ~np.asarray(kp["occluded"])
        total += int(inside.sum())
        for cos in agree:
            got = derive_keypoint_labels(panda, meta, read_mask(seg_p), "ctrnetx", back_facing_cos=cos)
            assert got["in_frame"] == kp["in_frame"]
            assert np.allclose(np.asarray(got["uv"])[inside], np.asarray(kp["uv"])[inside], atol=1e-3)
            vis_derived = inside & ~np.asarray(got["occluded"])
            agree[cos] += int((vis_derived == vis_stored)[inside].sum())
    assert total > 0
    assert agree[0.2] / total > 0.8
    assert agree[0.2] > agree[2.0]


def test_frame_dataset_labels_a_set_the_data_was_not_made_with(partial_set, panda):
    from ctrnetx.data.frames import FrameDataset, list_frames

    out, _ = partial_set
    ds = FrameDataset(list_frames([out]), "dense", list(panda.part_names), (160, 120))
    item = ds[0]
    assert item["uv"].shape == (27, 2)
    with open(frame_paths(out, 0)[2]) as f:
        meta = json.load(f)
    stored = np.asarray(meta["keypoints"]["ctrnetx"]["uv"])
    inside = np.asarray(meta["keypoints"]["ctrnetx"]["in_frame"])
    assert np.allclose(item["uv"][:12].numpy()[inside], stored[inside], atol=1e-3)  # dense starts with ctrnetx


def test_hidden_keypoints_are_taught_no_peak_unless_asked(partial_set, panda):
    from ctrnetx.data.frames import FrameDataset, list_frames

    out, _ = partial_set
    files = list_frames([out])
    none = FrameDataset(files, "dense", list(panda.part_names), (160, 120), occluded_target="none")
    peak = FrameDataset(files, "dense", list(panda.part_names), (160, 120), occluded_target="peak")
    hidden_total = 0
    for i in range(len(files)):
        a, b = none[i], peak[i]
        hidden = b["in_frame"] & ~b["visible"]
        hidden_total += int(hidden.sum())
        assert not a["in_frame"][hidden].any()  # "none": no peak where the point is hidden
        assert torch.equal(a["in_frame"], a["visible"])
        assert torch.equal(a["weight"], b["weight"])
    assert hidden_total > 0
    with pytest.raises(ValueError, match="occluded_target"):
        FrameDataset(files, "dense", list(panda.part_names), (160, 120), occluded_target="maybe")


def test_settings_overrides_change_one_field_and_refuse_typos():
    from ctrnetx.errors import InputError
    from ctrnetx.overrides import apply_overrides

    base = config_from_options("episode", 160, 120, 4)
    cfg = apply_overrides(base, {"randomization": {"lighting": {"p_shadow": 1, "ambient": [0.1, 0.2]}}})
    assert cfg.randomization.lighting.p_shadow == 1.0 and cfg.randomization.lighting.ambient == (0.1, 0.2)
    assert cfg.randomization.image == base.randomization.image and base.randomization.lighting.p_shadow != 1.0
    with pytest.raises(InputError, match="unknown setting randomization.lighting.p_shadows"):
        apply_overrides(base, {"randomization": {"lighting": {"p_shadows": 1}}})
    with pytest.raises(InputError, match="must be a number"):
        apply_overrides(base, {"randomization": {"lighting": {"p_shadow": "often"}}})
    with pytest.raises(InputError, match="whole number"):
        apply_overrides(base, {"randomization": {"background": {"num_textures": 2.5}}})
    assert apply_overrides(base, {"randomization": {"background": {"num_textures": 8.0}}}).randomization.background.num_textures == 8
    with pytest.raises(InputError, match="list of 2"):
        apply_overrides(base, {"randomization": {"lighting": {"ambient": [0.1]}}})
    with pytest.raises(InputError, match="own command-line option"):
        apply_overrides(base, {"width": 64}, locked=("width",))


def test_two_workers_make_the_same_data_as_one_in_a_process_that_used_torch(tmp_path):
    import subprocess
    import sys

    one, two = str(tmp_path / "one"), str(tmp_path / "two")
    script = (
        "import torch\n"
        "from ctrnetx.data.synth_writer import SynthJob, config_from_options, generate\n"
        "(torch.randn(2000, 2000) * 2).sum()\n"  # starts torch's thread pool in this process
        "cfg = config_from_options('partial', 96, 72, 5)\n"
        f"generate(SynthJob({one!r}, 8, seed=7, workers=1), cfg, progress=False)\n"
        f"generate(SynthJob({two!r}, 8, seed=7, workers=2), cfg, progress=False)\n"
    )
    subprocess.run([sys.executable, "-c", script], timeout=300, check=True)  # a worker that hangs fails here
    for i in range(8):
        for a, b in zip(frame_paths(one, i), frame_paths(two, i)):
            with open(a, "rb") as fa, open(b, "rb") as fb:
                assert fa.read() == fb.read(), f"{os.path.basename(a)} differs between 1 and 2 workers"


def test_settings_set_an_optional_number():
    from ctrnetx.errors import InputError
    from ctrnetx.overrides import apply_overrides
    from ctrnetx.pipeline.calibrate import CalibrationConfig

    assert apply_overrides(CalibrationConfig(), {"keypoint_shrink": 1}).keypoint_shrink == 1.0
    assert apply_overrides(CalibrationConfig(), {"keypoint_shrink": None}).keypoint_shrink is None
    with pytest.raises(InputError, match="must be a number"):
        apply_overrides(CalibrationConfig(), {"keypoint_shrink": "a lot"})


def test_settings_set_a_list_of_any_length_where_the_field_takes_one():
    from ctrnetx.errors import InputError
    from ctrnetx.overrides import apply_overrides
    from ctrnetx.pipeline.calibrate import CalibrationConfig

    cfg = CalibrationConfig()
    assert apply_overrides(cfg, {"outline_start_rotations_deg": []}).outline_start_rotations_deg == ()
    assert apply_overrides(cfg, {"outline_start_rotations_deg": [3, 6, 9]}).outline_start_rotations_deg == (3.0, 6.0, 9.0)
    with pytest.raises(InputError, match=r"outline_start_rotations_deg\[1\] must be a number"):
        apply_overrides(cfg, {"outline_start_rotations_deg": [3, "wide"]})
    with pytest.raises(InputError, match="must be a list"):
        apply_overrides(cfg, {"outline_start_rotations_deg": 4})


def test_full_view_camera_sees_every_point_even_when_sampling_fails(panda):
    from ctrnetx.data.scenes import _inside, _project, camera_full
    from ctrnetx.geometry.intrinsics import Intrinsics

    intr = Intrinsics(200.0, 200.0, 159.5, 119.5, 320, 240)
    q = torch.zeros(1, panda.num_joints, dtype=torch.float64)
    pts = panda.forward_kinematics(q)[0, :, :3, 3].numpy()
    for seed in range(3):
        # a fill of 5 image widths can never be met: the sampler must still return a full view
        T = camera_full(pts, intr, np.random.default_rng(seed), fill=(5.0, 5.0))
        uv, z = _project(T, intr, pts)
        assert _inside(uv, z, intr, 0.03).all()


def test_generation_leaves_no_temporary_files(tmp_path, monkeypatch):
    import tempfile

    scratch = tmp_path / "tmp"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))
    generate(SynthJob(str(tmp_path / "out"), 2, seed=1, workers=1), config_from_options("full", 96, 72, 5), progress=False)
    # only the shared caches (simplified meshes, texture files named by content) stay
    assert sorted(os.listdir(scratch)) == ["ctrnetx-mesh-cache", "ctrnetx-texture-cache"]
    textures = os.listdir(scratch / "ctrnetx-texture-cache")
    generate(SynthJob(str(tmp_path / "again"), 2, seed=2, workers=1), config_from_options("full", 96, 72, 5), progress=False)
    assert sorted(os.listdir(scratch)) == ["ctrnetx-mesh-cache", "ctrnetx-texture-cache"]
    assert sorted(os.listdir(scratch / "ctrnetx-texture-cache")) == sorted(textures)


def test_partial_view_camera_is_never_a_rejected_one(panda, monkeypatch):
    from ctrnetx.data import scenes
    from ctrnetx.data.scenes import camera_partial
    from ctrnetx.geometry.intrinsics import Intrinsics

    intr = Intrinsics(200.0, 200.0, 159.5, 119.5, 320, 240)
    pts = panda.forward_kinematics(torch.zeros(1, panda.num_joints, dtype=torch.float64))[0, :, :3, 3].numpy()
    for seed in range(20):
        T = camera_partial(pts, intr, np.random.default_rng(seed))
        eye = -T[:3, :3].T @ T[:3, 3]
        assert eye[2] >= 0.05 and np.linalg.norm(pts - eye, axis=1).min() >= 0.2
    # when no position is clear (every check fails) it is an error, not the last rejected camera
    monkeypatch.setattr(scenes, "_partial_eye_ok", lambda eye, points: False)
    with pytest.raises(RuntimeError, match="camera_partial"):
        camera_partial(pts, intr, np.random.default_rng(0))


def test_partial_close_ups_aim_at_the_tool_and_leave_default_views_alone(panda):
    from ctrnetx.data.scenes import camera_partial
    from ctrnetx.geometry.intrinsics import Intrinsics
    from ctrnetx.render.randomize import CameraConfig

    intr = Intrinsics(200.0, 200.0, 159.5, 119.5, 320, 240)
    pts = panda.forward_kinematics(torch.zeros(1, panda.num_joints, dtype=torch.float64))[0, :, :3, 3].numpy()
    tool = pts[panda.link_index("panda_link8")]
    close = CameraConfig(p_partial_aim_tool=1.0, partial_tool_distance_m=(0.25, 0.5))
    for seed in range(10):
        T = camera_partial(pts, intr, np.random.default_rng(seed), close, tool)
        eye = -T[:3, :3].T @ T[:3, 3]
        tool_cam = T[:3, :3] @ tool + T[:3, 3]
        # in front of the camera, near the optical axis, from the close-up range (+ aim noise)
        assert 0.15 < tool_cam[2] < 0.6
        assert np.linalg.norm(tool_cam[:2]) < 0.2 * tool_cam[2] + 0.12
        assert np.linalg.norm(pts - eye, axis=1).min() >= 0.2
    # without close-ups a config gives exactly the views of the default (same seed, same camera)
    for seed in range(5):
        a = camera_partial(pts, intr, np.random.default_rng(seed))
        b = camera_partial(pts, intr, np.random.default_rng(seed), CameraConfig(), tool)
        np.testing.assert_array_equal(a, b)


def test_joint_sampler_never_returns_an_implausible_draw(panda):
    from ctrnetx.data.scenes import JointSamplingConfig, _plausible, sample_joints

    cfg = JointSamplingConfig()
    for seed in range(5):
        assert _plausible(panda, sample_joints(panda, np.random.default_rng(seed), cfg), cfg)
    impossible = JointSamplingConfig(min_link_gap_m=10.0)  # no pose keeps links 10 m apart
    with pytest.raises(RuntimeError, match="no plausible joint vector"):
        sample_joints(panda, np.random.default_rng(0), impossible, tries=5)


def test_mounted_plates_show_as_the_flange_in_the_robot_mask(tmp_path, panda):
    """A plate on the flange (`p_tool_attachment`) is rendered and labelled as the flange link;
    without it the flange (which has no mesh of its own) has no pixels."""
    flange = panda.link_index(panda.flange_link) + 1  # seg stores link index + 1

    def flange_pixels(p: float) -> list[int]:
        cfg = config_from_options("partial", 160, 120, 5)
        ap = cfg.randomization.appearance
        ap.p_tool_attachment, ap.p_stand_in_tool, ap.p_hide_tool = p, 0.0, 0.0
        cfg.randomization.camera.p_partial_aim_tool = 1.0  # close-ups of the hand
        out = str(tmp_path / f"p{p}")
        generate(SynthJob(out, 6, seed=4, workers=1), cfg, progress=False)
        return [int((read_mask(frame_paths(out, i)[1]) == flange).sum()) for i in range(6)]

    assert sum(flange_pixels(0.0)) == 0
    assert sum(px > 20 for px in flange_pixels(1.0)) >= 3


def test_board_images_are_two_toned_patterns():
    from ctrnetx.render.randomize import board_image

    for seed in range(6):
        img = board_image(np.random.default_rng(seed), 96, 64)
        grey = img.mean(-1)
        dark = grey < 128
        assert img.shape == (64, 96, 3) and img.dtype == np.uint8
        assert 0.05 < dark.mean() < 0.8  # a pattern, not a blank or a black plate
        assert len(np.unique(grey)) == 2  # one ink, one paper


def test_a_base_mount_is_scenery_under_the_base_and_the_table_lies_at_its_foot(panda):
    """A mount under the base (`p_base_mount`) is rendered as another object, hides none of the
    robot's pixels from a camera above it, and puts the table at its foot."""
    from ctrnetx.data.scenes import sample_joints
    from ctrnetx.data.synth import SampleMaker
    from ctrnetx.render.synthetic import OTHER_OBJECT

    cfg = config_from_options("full", 160, 120, 5)
    cl = cfg.randomization.clutter
    cl.p_base_mount, cl.p_table, cl.num_distractors = 1.0, 1.0, (0, 0)
    maker = SampleMaker(panda, cfg)
    r = maker.renderer
    try:
        for seed in range(4):
            rng = np.random.default_rng(seed)
            q = sample_joints(panda, rng, cfg.joints)
            scene = maker.new_scene(rng, q, "full")
            assert any(_prop_z(r, p) > -50 for p in r.mount_parts), "no mount placed"
            assert scene.table is not None and -0.85 < scene.table.height_m < -0.009  # at the mount's foot, not at z = 0
            raw_mounted = r.render(scene.intr, scene.T_cam_base, scene.light)  # before the table is drawn
            with_mount = maker.render_frame(np.random.default_rng(0), scene, q)
            for prop in r.mount_parts:
                r.place_prop(prop, None)
            raw_bare = r.render(scene.intr, scene.T_cam_base, scene.light)
            without = maker.render_frame(np.random.default_rng(0), scene, q)
            assert (raw_mounted.seg == OTHER_OBJECT).sum() > 50 and (raw_bare.seg == OTHER_OBJECT).sum() == 0
            assert np.linalg.inv(scene.T_cam_base)[2, 3] > 0.05  # the camera looks down on the mount
            np.testing.assert_array_equal(with_mount["seg"] >= 0, without["seg"] >= 0)
    finally:
        maker.close()


def _prop_z(renderer, prop) -> float:
    """The z (m) of a prop's body in the renderer's pybullet world; hidden props sit at z = -100."""
    import pybullet as pb

    return pb.getBasePositionAndOrientation(prop.body, physicsClientId=renderer.client)[0][2]


def test_a_robot_spec_named_by_a_relative_path_is_found_from_any_working_directory(tmp_path, monkeypatch):
    import shutil
    from importlib import resources

    from ctrnetx.data.episode import load_episode, robot_ref_of
    from ctrnetx.data.frames import FrameDataset, list_frames
    from ctrnetx.robot.spec import load_robot

    work = tmp_path / "work"
    (work / "specs").mkdir(parents=True)
    shutil.copy(str(resources.files("ctrnetx.robot") / "robots" / "panda.yaml"), work / "specs" / "mine.yaml")
    monkeypatch.chdir(work)  # the spec is named relative to where the data is made
    generate(SynthJob("eps", 1, seed=5, workers=1, robot="specs/mine.yaml"), config_from_options("episode", 96, 64, 2), progress=False)
    generate(SynthJob("frames", 2, seed=5, workers=1, robot="specs/mine.yaml"), config_from_options("full", 96, 64, 5), progress=False)
    generate(SynthJob("frames", 3, seed=5, workers=1, robot="specs/mine.yaml"), config_from_options("full", 96, 64, 5), progress=False)  # resumes
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # ... and read from somewhere else
    ep_dir = str(work / "eps" / "episodes" / "episode_00000")
    ref = robot_ref_of(ep_dir)
    assert os.path.samefile(ref, work / "specs" / "mine.yaml")
    robot = load_robot(ref)
    assert len(load_episode(ep_dir, robot.joint_names)) == 2
    files = [f for f in list_frames([str(work / "frames")]) if not f.endswith("ground_truth.json")]
    assert len(files) == 3
    item = FrameDataset(files, "ctrnetx", list(robot.part_names), (96, 64), None)[0]
    assert item["uv"].shape[0] == len(robot.keypoint_set("ctrnetx").names)
