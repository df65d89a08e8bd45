"""The built-in Panda model: small, loadable, consistent with the robot, documented."""

import os

import torch

from ctrnetx.models.store import default_model_path, load_model, model_metadata


def test_shipped_model_is_small_and_matches_the_robot(panda):
    path = default_model_path("panda")
    assert os.path.getsize(path) <= 25 * 1024 * 1024
    model = load_model()
    kp = panda.keypoint_set(model.cfg.keypoint_set)
    assert model.cfg.keypoint_names == list(kp.names)
    assert model.cfg.part_names == list(panda.part_names)
    with torch.no_grad():
        out = model(torch.rand(1, 3, model.cfg.input_height, model.cfg.input_width))
    assert out.heatmaps.shape[1] == len(kp)
    meta = model_metadata(path)
    assert "step" in meta


def test_model_card_describes_the_shipped_model():
    card = os.path.join(os.path.dirname(default_model_path("panda")), "MODEL_CARD.md")
    text = open(card).read()
    for needed in ("ctrnetx train keypoints", "ctrnetx synth", "median", "PCK"):
        assert needed in text


def test_shipped_model_detects_and_calibrates_a_full_view_episode(tmp_path, panda):
    """An accuracy floor, not a benchmark: on a fixed full-view episode the shipped model's
    keypoints land within a few pixels and the batch pose within centimetres; an untrained or
    mismatched model misses both by far."""
    import numpy as np

    from ctrnetx.data.episode import load_episode
    from ctrnetx.data.synth_writer import SynthJob, config_from_options, generate
    from ctrnetx.eval.episode_eval import episode_errors, load_ground_truth
    from ctrnetx.geometry.intrinsics import project_with_depth
    from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate

    import dataclasses

    cfg = dataclasses.replace(config_from_options("episode", 320, 240, 16), p_episode_partial=0.0)
    generate(SynthJob(str(tmp_path), 1, seed=7, workers=1), cfg, progress=False)
    ep_dir = str(tmp_path / "episodes" / "episode_00000")
    ep = load_episode(ep_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(ep_dir)["T_cam_base"])
    model = load_model()
    cal = calibrate(ep, panda, model, CalibrationConfig(bootstrap=0), progress=False)
    assert cal.T_cam_base is not None
    err = episode_errors(cal.T_cam_base, T_true, panda, ep.joints)
    assert err["add_m"] < 0.1, err
    kp3d = panda.keypoints(torch.as_tensor(ep.joints), model.cfg.keypoint_set).numpy()
    ref, _ = project_with_depth(T_true, ep.intrinsics.K, kp3d)
    used, uv = cal.used, cal.uv
    assert np.median(np.linalg.norm(uv - ref, axis=-1)[used]) < 10.0


def test_a_larger_network_input_still_gives_keypoints_in_image_pixels(tmp_path, panda):
    """`detect_input_scale` changes only the network's input size: the detections stay in the
    original image's pixels (near the truth at either size) and the network sees 384x288 for a
    320x240 image at 1.5."""
    import dataclasses

    import numpy as np

    from ctrnetx.data.episode import load_episode
    from ctrnetx.data.io import read_image
    from ctrnetx.data.synth_writer import SynthJob, config_from_options, generate
    from ctrnetx.eval.episode_eval import load_ground_truth
    from ctrnetx.geometry.intrinsics import project_with_depth
    from ctrnetx.pipeline.detect import detect, network_input_size

    cfg = dataclasses.replace(config_from_options("episode", 320, 240, 4), p_episode_partial=0.0)
    generate(SynthJob(str(tmp_path), 1, seed=7, workers=1), cfg, progress=False)
    ep_dir = str(tmp_path / "episodes" / "episode_00000")
    ep = load_episode(ep_dir, panda.joint_names)
    model = load_model().eval()
    assert network_input_size(model, 320, 240) == (256, 192)
    assert network_input_size(model, 320, 240, 1.5) == (384, 288)
    images = [read_image(ep.image_path(i)) for i in range(len(ep))]
    kp3d = panda.keypoints(torch.as_tensor(ep.joints), model.cfg.keypoint_set).numpy()
    ref, _ = project_with_depth(np.asarray(load_ground_truth(ep_dir)["T_cam_base"]), ep.intrinsics.K, kp3d)
    for scale in (1.0, 1.5):
        det = detect(model, images, "dark", scale)
        ok = det.confidence >= 0.1  # the pipeline's confidence threshold
        assert ok.sum() >= 12, (scale, ok.sum())
        # pixels mapped back wrongly (network-input pixels) would be off by a fifth of the image
        assert np.median(np.linalg.norm(det.uv - ref, axis=-1)[ok]) < 25.0, scale


def test_a_small_robot_is_detected_again_on_a_crop_and_mapped_back(tmp_path, panda):
    """A full view shrunk to 0.4 of its size inside a grey frame: the robot spans less than
    `ZoomConfig.below`, so `detect_zoomed` detects again on a crop around it; its keypoints are
    in the full image's pixels and closer to the truth than the single pass's. A robot at the
    size the network knows, or a first pass without enough confident keypoints, is left to the
    single pass."""

    import cv2
    import numpy as np

    from ctrnetx.geometry.intrinsics import rescale_pixels
    from ctrnetx.pipeline.detect import ZoomConfig, detect, detect_zoomed, robot_box, zoom_window

    ep_dir, ep, model, ref, images = _full_view_episode(tmp_path, panda)
    offset = np.array([150, 40])
    small = []
    for im in images:
        canvas = np.full_like(im, 120)
        canvas[offset[1] : offset[1] + 96, offset[0] : offset[0] + 128] = cv2.resize(im, (128, 96), interpolation=cv2.INTER_AREA)
        small.append(canvas)
    ref_small = rescale_pixels(ref, 0.4, 0.4) + offset
    one = detect(model, small)
    box = robot_box(one.mask_prob[0], 320, 240)
    assert box is not None and zoom_window(box, 320, 240, ZoomConfig()) is not None, box
    zoomed = detect_zoomed(model, small, zoom=ZoomConfig())
    assert zoomed.zoomed.all()
    # a first pass with fewer confident keypoints than a pose needs (here: asked for more than the
    # 27 the model has) is no robot to zoom on
    assert not detect_zoomed(model, small, zoom=ZoomConfig(min_keypoints=28)).zoomed.any()

    def median_error(det, truth):
        ok = det.confidence >= 0.1
        return float(np.median(np.linalg.norm(det.uv - truth, axis=-1)[ok]))

    assert median_error(zoomed, ref_small) < 0.8 * median_error(one, ref_small)
    assert median_error(zoomed, ref_small) < 8.0  # px in the full image (5.3 measured; one pass 10.2)
    # the crop's mask lands where the robot is in the full frame
    mask = zoomed.mask_prob[0] > 0.5
    ys, xs = np.nonzero(mask)
    gh, gw = mask.shape
    assert offset[0] - 5 <= xs.mean() * 320 / gw <= offset[0] + 133 and offset[1] - 5 <= ys.mean() * 240 / gh <= offset[1] + 101
    # the original frames: nothing to zoom, the same detections as one pass
    full = detect_zoomed(model, images, zoom=ZoomConfig())
    assert not full.zoomed.any()
    np.testing.assert_array_equal(full.uv, detect(model, images).uv)


def test_a_tracked_small_robot_is_detected_in_one_pass_and_lost_tracks_fall_back(tmp_path, panda):
    """A `RobotTrack` carries the small robot's box from one batch to the next: the next batch is
    detected on the crop around it alone, as close to the truth as with both passes. Where the
    robot is no longer in that crop (moved across the image) or no longer small (a full view),
    the frames get both passes, with the same result as without a track."""
    import cv2
    import numpy as np

    from ctrnetx.geometry.intrinsics import rescale_pixels
    from ctrnetx.pipeline.detect import RobotTrack, ZoomConfig, detect_zoomed

    ep_dir, ep, model, ref, images = _full_view_episode(tmp_path, panda)

    def shrunk(offset):
        out = []
        for im in images:
            canvas = np.full_like(im, 120)
            canvas[offset[1] : offset[1] + 96, offset[0] : offset[0] + 128] = cv2.resize(im, (128, 96), interpolation=cv2.INTER_AREA)
            out.append(canvas)
        return out, rescale_pixels(ref, 0.4, 0.4) + np.array(offset)

    def median_error(det, truth):
        ok = det.confidence >= 0.1
        return float(np.median(np.linalg.norm(det.uv - truth, axis=-1)[ok]))

    zoom = ZoomConfig()
    left, ref_left = shrunk((30, 40))
    track = RobotTrack()
    first = detect_zoomed(model, left, zoom=zoom, track=track)  # no box yet: both passes
    assert first.zoomed.all() and track.frames_tried == 0 and track.box is not None
    u0, v0, u1, v1 = track.box
    assert 20 <= u0 < u1 <= 168 and 30 <= v0 < v1 <= 146, track.box  # around the robot's 128x96 px at (30, 40)
    tracked = detect_zoomed(model, left, zoom=zoom, track=track)
    assert track.frames_tried == len(left) and track.frames_tracked == len(left)
    assert tracked.zoomed.all()
    both = detect_zoomed(model, left, zoom=zoom)
    assert median_error(tracked, ref_left) < 8.0 and median_error(tracked, ref_left) < median_error(both, ref_left) + 2.0
    # the robot now on the right: the track's crop (left) misses it
    right, _ = shrunk((170, 120))
    moved = detect_zoomed(model, right, zoom=zoom, track=track)
    assert track.frames_tried == 2 * len(left) and track.frames_tracked == len(left)
    np.testing.assert_array_equal(moved.uv, detect_zoomed(model, right, zoom=zoom).uv)
    assert track.box is not None and track.box[0] > 150  # follows the robot to the right
    # a full view after a small one: both passes (here: none needed), as without a track
    whole = detect_zoomed(model, images, zoom=zoom, track=track)
    assert track.frames_tracked == len(left) and not whole.zoomed.any() and track.box is None
    np.testing.assert_array_equal(whole.uv, detect_zoomed(model, images, zoom=zoom).uv)


def test_a_robot_too_small_for_the_first_pass_is_found_by_a_search(tmp_path, panda):
    """A full view at its own resolution in the middle of a frame 5 times its size: the first
    pass finds no keypoint, `search_window` finds the robot on tiles, and `detect_in_window` puts
    its keypoints, in the large frame's pixels, as close to the truth as in the original frames.
    The same frames with the robot painted out give no window: the search finds no robot in
    what is left."""
    import os

    import cv2
    import numpy as np

    from ctrnetx.data.io import read_mask
    from ctrnetx.eval.episode_eval import load_ground_truth
    from ctrnetx.pipeline.detect import SearchConfig, ZoomConfig, detect, detect_in_window, search_window

    ep_dir, ep, model, ref, images = _full_view_episode(tmp_path, panda)
    offset = np.array([700, 500])
    rng = np.random.default_rng(0)
    large, empty = [], []
    for i, im in enumerate(images):
        frame = np.clip(114 + rng.normal(0, 4, (1200, 1600, 3)), 0, 255).astype(np.uint8)
        painted_out = frame.copy()
        frame[500:740, 700:1020] = im
        robot = cv2.dilate((read_mask(os.path.join(ep_dir, "masks", f"{i:05d}.png")) > 0).astype(np.uint8), np.ones((7, 7), np.uint8))
        painted_out[500:740, 700:1020] = cv2.inpaint(im, robot, 5, cv2.INPAINT_TELEA)
        large.append(frame)
        empty.append(painted_out)
    first = detect(model, large)
    assert (first.confidence >= 0.1).sum() == 0  # the first pass sees no robot at 1/5 of its size

    window = search_window(model, large, SearchConfig(), ZoomConfig())
    assert window is not None
    x0, y0, cw, ch = window
    assert x0 <= 700 + 80 and x0 + cw >= 1020 - 80 and y0 <= 500 + 60 and y0 + ch >= 740 - 60  # around the robot
    assert cw < 800  # and much closer than the full frame
    first.zoomed = np.zeros(len(large), bool)
    kept = detect_in_window(model, large, first, list(range(len(large))), window, 4, 0.1)
    assert kept == len(large) and first.zoomed.all()

    def median_error(det, truth):
        ok = det.confidence >= 0.1
        return float(np.median(np.linalg.norm(det.uv - truth, axis=-1)[ok]))

    original = median_error(detect(model, images), ref)
    assert median_error(first, ref + offset) < 1.2 * original  # 14.3 px measured, 16.2 px in the original frames
    assert search_window(model, empty, SearchConfig(), ZoomConfig()) is None

    # the same frames calibrated: the search runs inside `run_detection`, and the RANSAC radius
    # follows the view the network saw (the window), not the large frame
    from ctrnetx.data.episode import Episode
    from ctrnetx.data.io import write_image
    from ctrnetx.eval.metrics import add_error
    from ctrnetx.geometry.intrinsics import Intrinsics
    from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate_from_detections, resolve_config, run_detection

    os.makedirs(tmp_path / "large" / "images")
    names = [f"{i:05d}.png" for i in range(len(large))]
    for name, frame in zip(names, large):
        write_image(str(tmp_path / "large" / "images" / name), frame)
    intr = ep.intrinsics
    big = Episode(str(tmp_path / "large"), Intrinsics(intr.fx, intr.fy, intr.cx + 700, intr.cy + 500, 1600, 1200), names, ep.joints, ep.joint_names, ep.robot_ref)
    cfg = resolve_config(CalibrationConfig(outline=False, bootstrap=0), model)
    det = run_detection(model, big, cfg, progress=False)
    assert det.search_window is not None and det.zoomed.all()
    cal = calibrate_from_detections(big, panda, model.cfg.keypoint_set, list(model.cfg.part_names), det, cfg)
    assert abs(cal.summary["reprojection_threshold_px"] - 0.04 * np.hypot(*det.search_window[2:])) < 1e-6
    T_true = np.asarray(load_ground_truth(ep_dir)["T_cam_base"])
    eval_pts = panda.keypoints(torch.as_tensor(big.joints), "dream").numpy()
    assert max(add_error(cal.T_cam_base, T_true, eval_pts[i]) for i in range(len(big))) < 0.05  # m
    assert run_detection(model, big, resolve_config(CalibrationConfig(detect_search_below=0.0), model), progress=False).search_window is None


def _full_view_episode(tmp_path, panda):
    """A rendered 4-frame full-view episode (seed 7): its folder, the loaded episode, the shipped
    model, the reference projections `(T, K, 2)` px of the model's keypoints and the images."""
    import dataclasses

    import numpy as np

    from ctrnetx.data.episode import load_episode
    from ctrnetx.data.io import read_image
    from ctrnetx.data.synth_writer import SynthJob, config_from_options, generate
    from ctrnetx.eval.episode_eval import load_ground_truth
    from ctrnetx.geometry.intrinsics import project_with_depth

    cfg = dataclasses.replace(config_from_options("episode", 320, 240, 4), p_episode_partial=0.0)
    generate(SynthJob(str(tmp_path), 1, seed=7, workers=1), cfg, progress=False)
    ep_dir = str(tmp_path / "episodes" / "episode_00000")
    ep = load_episode(ep_dir, panda.joint_names)
    model = load_model().eval()
    kp3d = panda.keypoints(torch.as_tensor(ep.joints), model.cfg.keypoint_set).numpy()
    ref, _ = project_with_depth(np.asarray(load_ground_truth(ep_dir)["T_cam_base"]), ep.intrinsics.K, kp3d)
    return ep_dir, ep, model, ref, [read_image(ep.image_path(i)) for i in range(len(ep))]
