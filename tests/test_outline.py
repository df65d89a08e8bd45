"""Outline alignment (`pipeline.outline`) on rendered episodes: it pulls a wrong pose onto the
robot's image edges, leaves a pose alone when the image has no edges, and its parts do what
their docstrings say."""


from dataclasses import replace

import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from ctrnetx.data.episode import load_episode
from ctrnetx.eval.episode_eval import episode_errors, load_ground_truth
from ctrnetx.pipeline.outline import (
    OutlineAligner,
    OutlineConfig,
    align_outline,
    choose_start,
    distinct_configurations,
    episode_frames,
    image_gradient,
    nearest_edges,
    representative_frames,
    robot_centre,
    start_poses,
)


@pytest.fixture(scope="module")
def episode_dir(render_episode):
    return render_episode(seed=21, frames=10, full_view=True)  # every link's outline in the image


def _moved(T, deg, metres, seed=0):
    rng = np.random.default_rng(seed)
    axis = rng.normal(size=3)
    out = T.copy()
    out[:3, :3] = Rotation.from_rotvec(np.radians(deg) * axis / np.linalg.norm(axis)).as_matrix() @ T[:3, :3]
    direction = rng.normal(size=3)
    out[:3, 3] = T[:3, 3] + metres * direction / np.linalg.norm(direction)
    return out


def test_a_wrong_pose_is_pulled_onto_the_robot_edges(episode_dir, panda):
    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    T0 = _moved(T_true, 2.0, 0.04)
    before = episode_errors(T0, T_true, panda, ep.joints)
    T, record = align_outline(ep, panda, T0, OutlineConfig(bootstrap=10))
    after = episode_errors(T, T_true, panda, ep.joints)
    assert record["kept"] and record["edge_share_after"] > record["edge_share_before"]
    assert after["add_m"] < 0.2 * before["add_m"] and after["add_m"] < 0.008, (before, after)
    assert 0 < record["sigma_translation_m"] < 0.05 and "link_bootstrap_std_translation_m" in record


def test_an_image_without_edges_leaves_the_pose_alone(episode_dir, panda):
    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    T0 = _moved(T_true, 2.0, 0.04)
    frames = representative_frames(ep.joints, 40)
    flat = [np.full_like(img, 128) for img in episode_frames(ep, frames)]
    aligner = OutlineAligner(panda, OutlineConfig())
    try:
        T, record = aligner.align(T0, ep.joints[frames], flat, ep.intrinsics)
    finally:
        aligner.close()
    assert not record["kept"] and np.array_equal(T, T0)


def test_strongest_edge_along_the_normal_is_found_at_its_offset():
    img = np.zeros((40, 80), np.float32)
    img[:, 50:] = 200.0  # a vertical step between columns 49 and 50
    gx = np.zeros_like(img)
    gx[:, 1:-1] = (img[:, 2:] - img[:, :-2]) / 2
    grad = (gx, np.zeros_like(img))
    uv = np.array([[44.0, 20.0], [56.0, 10.0], [20.0, 20.0]])
    normals = np.array([[1.0, 0.0], [-1.0, 0.0], [1.0, 0.0]])
    offset, found = nearest_edges(grad, uv, normals, 8.0, 4.0)
    assert found[:2].all() and not found[2]  # the third point has no edge within 8 px
    assert abs(uv[0, 0] + offset[0] - 49.5) <= 0.5 and abs(uv[1, 0] - offset[1] - 49.5) <= 0.5


def test_frames_are_grouped_by_configuration():
    q = np.zeros((7, 3))
    q[1, 2] = 5e-4  # within the 1e-3 rad tolerance of frame 0
    q[3:5] = 0.5
    q[5] = [0.5, 0.5, 0.502]  # 2e-3 rad from frames 3-4: a configuration of its own
    q[6, 0] = 1.0
    groups = distinct_configurations(q)
    assert groups == [[0, 1, 2], [3, 4], [5], [6]]
    assert representative_frames(q, 40) == [1, 4, 5, 6]
    assert representative_frames(q, 2) == [1, 6]


def _true_keypoint_agreement(panda, ep, T_true, radius_px=16.0):
    """Pose -> share of the robot's dense keypoints that it reprojects within `radius_px` of where
    the true pose puts them: the detections of a perfect detector."""
    import torch

    from ctrnetx.geometry.intrinsics import project_with_depth

    kp3d = panda.keypoints(torch.as_tensor(ep.joints, dtype=torch.float64), "dense").numpy()
    uv_true, _ = project_with_depth(T_true, ep.intrinsics.K, kp3d)
    return lambda T: float((np.linalg.norm(project_with_depth(T, ep.intrinsics.K, kp3d)[0] - uv_true, axis=-1) < radius_px).mean())


def test_a_start_far_off_in_depth_is_replaced_by_a_depth_scaled_one(episode_dir, panda):
    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    T0 = T_true.copy()
    T0[:3, 3] *= 1.3  # 30 % too far: the outline is too small to reach the robot's edges
    agreement = _true_keypoint_agreement(panda, ep, T_true)
    cfg = OutlineConfig(bootstrap=0, rounds=8)
    T_plain, _ = align_outline(ep, panda, T0, cfg)
    T, record = align_outline(ep, panda, T0, cfg, agreement)
    plain = episode_errors(T_plain, T_true, panda, ep.joints)["add_m"]
    chosen = episode_errors(T, T_true, panda, ep.joints)["add_m"]
    assert record["start"] != "keypoints" and [r["chosen"] for r in record["starts"]].count(True) == 1
    assert chosen < 0.01 and chosen < 0.5 * plain, (chosen, plain)


def test_a_good_keypoint_estimate_keeps_its_start(episode_dir, panda):
    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    T0 = _moved(T_true, 0.5, 0.005)
    _, record = align_outline(ep, panda, T0, OutlineConfig(bootstrap=0, rounds=8), _true_keypoint_agreement(panda, ep, T_true))
    assert record["start"] == "keypoints"
    assert record["starts"][0]["keypoint_agreement"] > max(r["keypoint_agreement"] for r in record["starts"] if r.get("depth_scale") in (0.7, 1.4))


def test_single_frames_are_pulled_off_their_biased_keypoints_by_their_outline(episode_dir, panda):
    """Each frame's keypoints describe a pose 8 % too far (a biased detector); fitted on its
    outline and those keypoints together, most frames' poses move most of the way to the truth,
    and those that are kept put more of their outline on edges. A frame without a pose stays
    without one."""
    import torch

    from ctrnetx.geometry.intrinsics import project_with_depth
    from ctrnetx.pipeline.outline import align_frames

    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    T_bias = T_true.copy()
    T_bias[:3, 3] *= 1.08
    kp3d = panda.keypoints(torch.as_tensor(ep.joints, dtype=torch.float64), "dense").numpy()
    uv, z = project_with_depth(T_bias, ep.intrinsics.K, kp3d)
    used = (z > 0) & (uv[..., 0] >= 0) & (uv[..., 0] < ep.intrinsics.width) & (uv[..., 1] >= 0) & (uv[..., 1] < ep.intrinsics.height)
    candidates = [[("biased", T_bias.copy(), used[i])] for i in range(len(ep))]
    candidates[1] = []
    chosen, out, record, shares = align_frames(ep, panda, candidates, kp3d, uv, OutlineConfig())
    assert out[1] is None and chosen[1] is None and set(chosen) - {None} == {0}
    assert record["frames_with_pose"] == len(ep) - 1 and record["frames_kept"] >= 0.6 * record["frames_with_pose"]
    assert record["chosen"] == {"biased": len(ep) - 1}
    assert shares[1] is None and all(0.0 <= s <= 1.0 for i, s in enumerate(shares) if i != 1)
    assert record["edge_share_after"] >= record["edge_share_before"] + record["min_edge_gain"]
    before = episode_errors(T_bias, T_true, panda, ep.joints[:1])["add_m"]
    after = [episode_errors(T, T_true, panda, ep.joints[i:i + 1])["add_m"] for i, T in enumerate(out) if T is not None]
    assert np.median(after) < 0.4 * before, (before, after)


def test_each_frame_keeps_the_candidate_whose_outline_lies_on_edges(episode_dir, panda):
    """Two candidates per frame, one 25 % too far (beyond what the fit can pull back) and one
    near the truth, listed first and second: every frame keeps the second, whatever the order."""
    from ctrnetx.pipeline.outline import align_frames

    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    T_far = T_true.copy()
    T_far[:3, 3] *= 1.25
    T_near = _moved(T_true, 0.3, 0.005)
    none = np.zeros(1, bool)
    cfg = OutlineConfig(frame_keypoint_weight=0.0)
    frames = list(range(0, len(ep), 2))
    for want, order in ((1, (T_far, T_near)), (0, (T_near, T_far))):
        candidates = [[(f"c{k}", T.copy(), none) for k, T in enumerate(order)] if i in frames else [] for i in range(len(ep))]
        chosen, out, record, shares = align_frames(ep, panda, candidates, np.zeros((len(ep), 1, 3)), np.zeros((len(ep), 1, 2)), cfg)
        assert [chosen[i] for i in frames] == [want] * len(frames) and record["chosen"] == {f"c{want}": len(frames)}
        for i in frames:
            assert episode_errors(out[i], T_true, panda, ep.joints[i:i + 1])["add_m"] < 0.02


def test_a_frame_fitted_off_the_edges_is_fitted_again_from_the_wider_starts(episode_dir, panda):
    """A frame's only candidate is 25 % too far, beyond what its fit pulls back: with the wider
    starts (the depth scales of the episode alignment) its fit from depth x0.8 wins and ends near
    the truth; without them the frame ends where its fit ended, far off."""
    from ctrnetx.pipeline.outline import align_frames

    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    T_far = T_true.copy()
    T_far[:3, 3] *= 1.25
    none = np.zeros(1, bool)
    frames = [0, 5]
    candidates = [[("far", T_far.copy(), none)] if i in frames else [] for i in range(len(ep))]
    args = (np.zeros((len(ep), 1, 3)), np.zeros((len(ep), 1, 2)))
    base = OutlineConfig(frame_keypoint_weight=0.0, start_rotations_deg=())
    _, plain, plain_record, _ = align_frames(ep, panda, candidates, *args, base)
    chosen, wide, record, shares = align_frames(ep, panda, candidates, *args, replace(base, frame_wide_starts_below=0.95))
    assert "wide_starts" not in plain_record
    assert record["wide_starts"] == {"below_judged_share": 0.95, "min_gain": base.frame_wide_starts_min_gain, "frames": 2, "won": 2}
    assert record["candidates_fitted"] == 2 * (1 + len(base.start_depth_scales)) and record["chosen"] == {"far": 2}
    for i in frames:
        assert episode_errors(plain[i], T_true, panda, ep.joints[i:i + 1])["add_m"] > 0.05
        assert episode_errors(wide[i], T_true, panda, ep.joints[i:i + 1])["add_m"] < 0.02


def test_frames_in_time_order_are_also_fitted_from_the_frame_befores_pose(episode_dir, panda):
    """Frame 0's candidate is close to the truth, frame 1's is 25 % too far (beyond its fit's
    reach), frame 2 and later have none. With the track, frame 1's fit from frame 0's pose wins
    and every later frame gets the tracked pose, all near the truth; without it frame 1 stays
    far off and the frames without candidates get no pose."""
    from ctrnetx.pipeline.outline import align_frames

    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    T_far = T_true.copy()
    T_far[:3, 3] *= 1.25
    none = np.zeros(1, bool)
    candidates = [[("near", _moved(T_true, 1.0, 0.01), none)], [("far", T_far, none)]] + [[] for _ in range(len(ep) - 2)]
    args = (np.zeros((len(ep), 1, 3)), np.zeros((len(ep), 1, 2)))
    base = OutlineConfig(frame_keypoint_weight=0.0)
    chosen, plain, plain_record, _ = align_frames(ep, panda, candidates, *args, base)
    assert "track" not in plain_record and plain[2:] == [None] * (len(ep) - 2)
    assert episode_errors(plain[1], T_true, panda, ep.joints[1:2])["add_m"] > 0.05
    chosen, tracked, record, shares = align_frames(ep, panda, candidates, *args, replace(base, frame_track=True))
    assert chosen[:2] == [0, 0] and chosen[2:] == [None] * (len(ep) - 2)
    assert record["track"]["frames"] == len(ep) - 1 and record["track"]["won"] == len(ep) - 1 and record["track"]["without_pnp_pose"] == len(ep) - 2
    assert record["track"]["won_frames"] == list(range(1, len(ep)))
    assert record["frames_with_pose"] == len(ep) and all(s >= base.frame_track_alone_edge_share for s in shares[2:])
    for i in range(len(ep)):
        assert episode_errors(tracked[i], T_true, panda, ep.joints[i:i + 1])["add_m"] < 0.02, i


def test_the_pass_back_carries_a_late_good_pose_to_the_frames_before_it(episode_dir, panda):
    """The mirror image: only the last frame's candidate is close to the truth, the one before it
    is 25 % too far, the earlier frames have none. Forward alone, the far frame stays far off
    and the frames before the first candidate get no pose; with the pass back every frame gets
    the last frame's pose carried back, near the truth, each from the frame after it."""
    from ctrnetx.pipeline.outline import align_frames

    ep = load_episode(episode_dir, panda.joint_names)
    n = len(ep)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    T_far = T_true.copy()
    T_far[:3, 3] *= 1.25
    none = np.zeros(1, bool)
    candidates = [[] for _ in range(n - 2)] + [[("far", T_far, none)], [("near", _moved(T_true, 1.0, 0.01), none)]]
    args = (np.zeros((n, 1, 3)), np.zeros((n, 1, 2)))
    base = OutlineConfig(frame_keypoint_weight=0.0, frame_track=True)
    _, forward, record, _ = align_frames(ep, panda, candidates, *args, base)
    assert "backward" not in record["track"] and forward[: n - 2] == [None] * (n - 2)
    assert episode_errors(forward[n - 2], T_true, panda, ep.joints[n - 2:n - 1])["add_m"] > 0.05
    chosen, both, record, shares = align_frames(ep, panda, candidates, *args, replace(base, frame_track_backward=True))
    assert chosen == [None] * (n - 2) + [0, 0]
    assert record["track"]["backward"]["won"] == n - 1 and record["track"]["backward"]["without_pnp_pose"] == n - 2
    assert record["track"]["won_frames"] == list(range(n - 1)) and record["track"]["won_from"] == list(range(1, n))
    assert record["frames_with_pose"] == n and record["chosen"] == {"far": 1, "near": 1, "tracked outline": n - 2}
    assert all(s >= base.frame_track_alone_edge_share for s in shares[: n - 2])
    for i in range(n):
        assert episode_errors(both[i], T_true, panda, ep.joints[i:i + 1])["add_m"] < 0.02, i


def test_a_robot_standing_still_is_not_fitted_again_from_the_frame_befores_pose(episode_dir, panda):
    """Three identical frames with the same candidate: each frame's own fit ends where the frame
    before's did, so the tracked fit (which would start there) is skipped and counted; with the
    skip off it runs."""
    from ctrnetx.pipeline.outline import align_frames

    ep = load_episode(episode_dir, panda.joint_names)
    still = replace(ep, image_names=[ep.image_names[0]] * 3, joints=ep.joints[[0, 0, 0]])
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    candidates = [[("near", _moved(T_true, 1.0, 0.01), np.zeros(1, bool))] for _ in range(3)]
    args = (np.zeros((3, 1, 3)), np.zeros((3, 1, 2)))
    base = OutlineConfig(frame_keypoint_weight=0.0, frame_track=True)
    _, poses, record, _ = align_frames(still, panda, candidates, *args, base)
    assert record["track"]["skipped_at_own_fit"] == 2 and record["track"]["frames"] == 0 and record["candidates_fitted"] == 3
    assert np.array_equal(poses[1], poses[0]) and np.array_equal(poses[2], poses[0])
    _, _, record, _ = align_frames(still, panda, candidates, *args, replace(base, frame_track_skip_within_px=0.0))
    assert record["track"]["skipped_at_own_fit"] == 0 and record["track"]["frames"] == 2 and record["candidates_fitted"] == 5


def test_poses_that_project_the_keypoints_within_a_radius_count_as_the_same_start(panda):
    from ctrnetx.pipeline.outline import _same_start

    K = np.array([[300.0, 0, 160], [0, 300.0, 120], [0, 0, 1]])
    T = np.eye(4)
    T[2, 3] = 1.0
    points = np.array([[0.0, 0.0, 0.0], [0.1, 0.05, 0.2], [-0.1, 0.1, -0.1]])
    near, far = T.copy(), T.copy()
    near[0, 3] += 0.0005  # 0.15 px at 1 m
    far[0, 3] += 0.005  # 1.5 px
    assert _same_start(T, near, points, K, 0.5) and not _same_start(T, far, points, K, 0.5)
    assert not _same_start(T, T, points, K, 0.0)  # 0: never the same


def test_a_frame_without_edges_keeps_its_pose(episode_dir, panda):
    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    T0 = _moved(T_true, 2.0, 0.04)
    flat = np.full_like(episode_frames(ep, [0])[0], 128)
    aligner = OutlineAligner(panda, OutlineConfig())
    try:
        T, record = aligner.align_frame(T0, ep.joints[0], flat, ep.intrinsics, np.zeros((0, 3)), np.zeros((0, 2)))
    finally:
        aligner.close()
    assert not record["kept"] and np.array_equal(T, T0)


class _EdgesNearTheTruth:
    """Stands in for `OutlineAligner` in `choose_start`: leaves each start where it is and scores
    it by its rotation from `T_true` (share 1 at the truth, 0 at 20 deg and beyond), the way a
    cluttered image gives a narrow basin."""

    def __init__(self, robot, T_true, coarse_share=None):
        self.robot, self.T_true, self.cfg = robot, T_true, OutlineConfig(start_depth_scales=(0.9, 1.1), start_rotations_deg=(8.0,))
        self.coarse_share = coarse_share  # the share within the final search radius; None: the same as near the outline

    def align(self, T, joints, images, intr, rounds=None, uncertainty=True, require_gain=True, fine=True, share_within_px=None):
        deg = np.degrees(Rotation.from_matrix(T[:3, :3] @ self.T_true[:3, :3].T).magnitude())
        share = max(0.0, 1.0 - deg / 20.0)
        record = {"edge_share_after": share if self.coarse_share is None else self.coarse_share}
        if share_within_px is not None:
            record["edge_share_within_px_after"] = share
        return T, record


def test_a_start_turned_across_the_view_is_replaced_by_a_turned_one(episode_dir, panda):
    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    # the keypoint estimate: the truth turned 14 deg about the camera's y axis through the robot
    T0 = start_poses(T_true, robot_centre(panda, ep.joints), (), (14.0,))[3][1]
    aligner = _EdgesNearTheTruth(panda, T_true)
    rot = lambda T: episode_errors(T, T_true, panda, ep.joints)["rotation_deg"]  # noqa: E731
    # one step: the turn back by 8 deg wins (6 deg left)
    aligner.cfg.start_climb_steps = 0
    records, T = choose_start(aligner, T0, ep.joints, [], ep.intrinsics, lambda T: 1.0)
    assert len(records) == 1 + 2 + 4 and [r["chosen"] for r in records].count(True) == 1
    assert next(r for r in records if r["chosen"])["start"] == "turned -8 deg about camera y"
    assert abs(rot(T) - 6.0) < 0.2
    # climbing on from the winner: a second turn back (2 deg left), then nothing gains
    aligner.cfg.start_climb_steps = 2
    records, T = choose_start(aligner, T0, ep.joints, [], ep.intrinsics, lambda T: 1.0)
    assert len(records) == 1 + 2 + 4 + 4 + 4
    assert next(r for r in records if r["chosen"])["start"] == "turned -8 deg about camera y, then turned -8 deg about camera y"
    assert abs(rot(T) - 2.0) < 0.2
    # a turned start that explains the detections clearly worse does not win
    records, T = choose_start(aligner, T0, ep.joints, [], ep.intrinsics, lambda T: 1.0 if np.allclose(T, T0) else 0.9)
    assert records[0]["chosen"] and np.allclose(T, T0) and len(records) == 1 + 2 + 4


def test_starts_are_compared_by_the_edges_close_to_their_outline(episode_dir, panda):
    """In clutter every start finds an edge within the final search radius (3 px); only the share
    within `start_judge_within_px` (1 px) tells the start near the truth from the rest."""
    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    T0 = start_poses(T_true, robot_centre(panda, ep.joints), (), (8.0,))[3][1]  # turned 8 deg about y
    aligner = _EdgesNearTheTruth(panda, T_true, coarse_share=0.97)
    aligner.cfg.start_climb_steps = 0
    records, T = choose_start(aligner, T0, ep.joints, [], ep.intrinsics, lambda T: 1.0)
    assert next(r for r in records if r["chosen"])["start"] == "turned -8 deg about camera y"
    assert np.allclose(T, T_true, atol=1e-9) and records[0]["edge_share_within_judge_px"] == pytest.approx(0.6)
    # judged within the final search radius, no start gains: the keypoint estimate stays
    aligner.cfg.start_judge_within_px = None
    records, T = choose_start(aligner, T0, ep.joints, [], ep.intrinsics, lambda T: 1.0)
    assert records[0]["chosen"] and np.allclose(T, T0) and "edge_share_within_judge_px" not in records[0]


def test_a_start_whose_outline_lies_on_edges_wins_without_keypoint_agreement(episode_dir, panda):
    """Detections that are mostly wrong: every start but the keypoint estimate explains fewer of
    them. A start whose outline then lies almost entirely on edges (`trusted_edge_share`) still
    wins; one that only gains the margin does not."""
    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    T0 = start_poses(T_true, robot_centre(panda, ep.joints), (), (8.0,))[3][1]  # turned 8 deg about y: share 0.6
    aligner = _EdgesNearTheTruth(panda, T_true)
    aligner.cfg.start_climb_steps = 0
    agreement = lambda T: 0.3 if np.allclose(T, T0) else 0.2  # noqa: E731
    records, T = choose_start(aligner, T0, ep.joints, [], ep.intrinsics, agreement)
    assert next(r for r in records if r["chosen"])["start"] == "turned -8 deg about camera y"
    assert np.allclose(T, T_true, atol=1e-9)
    # the turned start's share (1.0) below the trusted share: the agreement rule holds
    aligner.cfg.trusted_edge_share = 1.01
    records, T = choose_start(aligner, T0, ep.joints, [], ep.intrinsics, agreement)
    assert records[0]["chosen"] and np.allclose(T, T0)
    # too few configurations to trust an outline over the detections
    aligner.cfg.trusted_edge_share = 0.95
    records, T = choose_start(aligner, T0, ep.joints[:2], [], ep.intrinsics, agreement)
    assert records[0]["chosen"]


def test_a_photograph_s_own_fit_as_a_start_is_judged_by_its_edges_alone(episode_dir, panda):
    """An extra start marked `judged_by_edges` (a photograph's own fit to its outline and
    keypoints) wins on its share of edges although it explains fewer of the detections than the
    keypoint estimate; the same start unmarked does not, in too few configurations to be
    trusted."""
    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    T0 = start_poses(T_true, robot_centre(panda, ep.joints), (), (8.0,))[3][1]  # turned 8 deg about y: share 0.6
    aligner = _EdgesNearTheTruth(panda, T_true)
    aligner.cfg.start_climb_steps, aligner.cfg.start_rotations_deg, aligner.cfg.start_depth_scales = 0, (), ()
    agreement = lambda T: 0.3 if np.allclose(T, T0) else 0.2  # noqa: E731
    one = ep.joints[:1]
    records, T = choose_start(aligner, T0, one, [], ep.intrinsics, agreement, [({"start": "single frames", "judged_by_edges": True}, T_true)])
    assert records[-1]["chosen"] and records[-1]["start"] == "single frames" and np.allclose(T, T_true)
    records, T = choose_start(aligner, T0, one, [], ep.intrinsics, agreement, [({"start": "single frames"}, T_true)])
    assert records[0]["chosen"] and np.allclose(T, T0)


def test_turned_starts_keep_the_robot_centre_in_place():
    T0 = np.eye(4)
    T0[:3, :3] = Rotation.from_rotvec([0.3, -0.2, 0.1]).as_matrix()
    T0[:3, 3] = [0.1, -0.05, 1.2]
    centre = np.array([0.05, 0.0, 0.4])
    starts = start_poses(T0, centre, (0.9,), (5.0,))
    assert [d["start"] for d, _ in starts] == ["keypoints", "depth x0.9"] + [f"turned {a} deg about camera {ax}" for ax in "xy" for a in ("+5", "-5")]
    c_cam = T0[:3, :3] @ centre + T0[:3, 3]
    for desc, T in starts[2:]:
        assert np.allclose(T[:3, :3] @ centre + T[:3, 3], c_cam)  # turned about the centre
        turn = Rotation.from_matrix(T[:3, :3] @ T0[:3, :3].T).as_rotvec()
        axis = np.eye(3)["xy".index(desc["axis"])]
        assert np.allclose(turn, np.radians(desc["rotation_deg"]) * axis)
    assert np.allclose(starts[1][1][:3, 3], 0.9 * T0[:3, 3]) and np.allclose(starts[1][1][:3, :3], T0[:3, :3])


def test_other_starts_are_skipped_only_when_none_could_win(episode_dir, panda):
    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    agreement = _true_keypoint_agreement(panda, ep, T_true)
    # a margin that a share of at most 1 cannot clear: the depth variants are not aligned at all
    _, record = align_outline(ep, panda, T_true, OutlineConfig(bootstrap=0, rounds=4, start_min_edge_gain=1.0), agreement)
    starts = record["starts"]
    assert record["start"] == "keypoints" and "skipped" not in starts[0]
    assert len(starts) == 1 + 6 + 2 * 4 and all("skipped" in r and "edge_share" not in r for r in starts[1:])
    # a margin it can clear: every start is aligned and scored
    _, record = align_outline(ep, panda, T_true, OutlineConfig(bootstrap=0, rounds=4, start_min_edge_gain=0.0), agreement)
    assert not any("skipped" in r for r in record["starts"])
    assert all(0 <= r["edge_share"] <= 1 for r in record["starts"])


def test_small_moves_reproject_the_last_outline_instead_of_rendering_again(episode_dir, panda):
    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    T0 = _moved(T_true, 2.0, 0.04)
    results = {}
    for px in (0.0, OutlineConfig().rerender_px):
        T, record = align_outline(ep, panda, T0, OutlineConfig(bootstrap=0, rerender_px=px))
        results[px] = (episode_errors(T, T_true, panda, ep.joints)["add_m"], record["renders"])
    (add_every, renders_every), (add_reused, renders_reused) = results[0.0], results[OutlineConfig().rerender_px]
    # 10 configurations, 15 rounds and the share after them (the share before is at the first
    # round's pose): at 0 px every new pose renders
    assert renders_every == 10 * 16
    assert renders_reused < 0.7 * renders_every
    assert add_reused < 0.008 and abs(add_reused - add_every) < 0.002, results
    # the same pose with the outline moved by under the limit: no new render
    aligner = OutlineAligner(panda, OutlineConfig(rerender_px=1.0))
    try:
        q = ep.joints[0]
        X, n, _ = aligner.outline(T_true, q, ep.intrinsics, 3.0)
        nudged = _moved(T_true, 0.0, 0.0005)
        X2, _, _ = aligner.outline(nudged, q, ep.intrinsics, 3.0)
        far = _moved(T_true, 0.0, 0.05)
        X3, _, _ = aligner.outline(far, q, ep.intrinsics, 3.0)
        assert aligner.renders == 2 and X2 is X and X3 is not X
    finally:
        aligner.close()


def test_the_keep_rule_counts_edges_at_the_alignments_precision(episode_dir, panda):
    """Within the final search radius (3 px) a pose 2 px off finds as many edges as the truth;
    within `keep_within_px` (1 px) it finds clearly fewer, and that share decides the keep."""
    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    T_off = T_true.copy()
    T_off[0, 3] += 2.0 * T_true[2, 3] / ep.intrinsics.fx  # about 2 px to the side
    frames = representative_frames(ep.joints, 40)
    images = episode_frames(ep, frames)
    cfg = OutlineConfig(bootstrap=0)
    aligner = OutlineAligner(panda, cfg)
    try:
        s = ep.intrinsics.width / 320
        grads = [image_gradient(img, cfg.image_blur_px * s) for img in images]
        share = lambda T, px: aligner.edge_share(T, ep.joints[frames], grads, ep.intrinsics, px * s)  # noqa: E731
        assert abs(share(T_true, 3.0) - share(T_off, 3.0)) < 0.02
        assert share(T_true, cfg.keep_within_px) > share(T_off, cfg.keep_within_px) + 0.08
        T, record = aligner.align(T_off, ep.joints[frames], images, ep.intrinsics, uncertainty=False)
    finally:
        aligner.close()
    assert record["kept"] and record["edge_share_within_keep_px_after"] > record["edge_share_within_keep_px_before"] + 0.08
    assert np.linalg.norm(T[:3, 3] - T_true[:3, 3]) < 0.5 * np.linalg.norm(T_off[:3, 3] - T_true[:3, 3])


def test_a_single_frames_fit_is_kept_by_the_edges_close_to_its_outline(episode_dir, panda):
    """A frame's pose 2 px to the side of the truth, its keypoints where the truth projects them:
    within the final search radius (3 px) the fitted pose finds no more edges than the start, so
    judged there the fit is thrown away; judged within `frame_judge_within_px` (1 px) it is kept,
    and it lies closer to the truth."""
    import torch

    from ctrnetx.geometry.intrinsics import project_with_depth

    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    f = len(ep) // 2
    T_off = T_true.copy()
    T_off[0, 3] += 2.0 * T_true[2, 3] / ep.intrinsics.fx  # about 2 px to the side
    image = episode_frames(ep, [f])[0]
    points = panda.keypoints(torch.as_tensor(ep.joints[f : f + 1], dtype=torch.float64), "dense").numpy()[0]
    uv = project_with_depth(T_true, ep.intrinsics.K, points)[0]
    results = {}
    for judge in (1.0, None):
        aligner = OutlineAligner(panda, OutlineConfig(frame_judge_within_px=judge))
        try:
            results[judge] = aligner.align_frame(T_off, ep.joints[f], image, ep.intrinsics, points, uv)
        finally:
            aligner.close()
    T_fine, fine = results[1.0]
    T_coarse, coarse = results[None]
    assert abs(coarse["edge_share_after"] - coarse["edge_share_before"]) < OutlineConfig().frame_min_edge_gain
    assert not coarse["kept"] and np.array_equal(T_coarse, T_off)
    assert fine["kept"] and fine["judged_share_after"] >= fine["judged_share_before"] + 0.02
    assert fine["edge_share_before"] == coarse["edge_share_before"]  # the verdict's share is the same either way
    off = np.linalg.norm(T_off[:3, 3] - T_true[:3, 3])
    assert np.linalg.norm(T_fine[:3, 3] - T_true[:3, 3]) < 0.5 * off


def test_the_radius_and_the_outline_pixels_follow_the_view_the_network_saw(episode_dir, panda):
    """Detections made on crops half the image's size (a small robot's second pass) halve the
    RANSAC radius and the outline alignment's pixel settings; detections on the whole image keep
    the image's. Both poses land on the truth (true keypoint projections)."""
    import torch

    from ctrnetx.geometry.intrinsics import project_with_depth
    from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate_from_detections
    from ctrnetx.pipeline.detect import Detections

    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    kp3d = panda.keypoints(torch.as_tensor(ep.joints), "dense").numpy()
    uv, _ = project_with_depth(T_true, ep.intrinsics.K, kp3d)
    n, k = uv.shape[:2]
    w, h = ep.intrinsics.width, ep.intrinsics.height
    cfg = CalibrationConfig(bootstrap=0, keypoint_shrink=1.0, outline_starts=False)
    for share in (1.0, 0.5):
        windows = np.tile(np.array([0, 0, round(w * share), round(h * share)]), (n, 1))
        det = Detections(uv, np.ones((n, k)), np.ones((n, 3)), np.zeros((n, 8, 8)), np.full(n, share < 1), None, windows)
        cal = calibrate_from_detections(ep, panda, "dense", list(panda.part_names), det, cfg)
        assert abs(cal.summary["reprojection_threshold_px"] - 0.04 * np.hypot(w * share, h * share)) < 0.5
        assert abs(cal.summary["outline"]["pixel_scale"] - share * w / 320) < 0.01
        assert episode_errors(cal.T_cam_base, T_true, panda, ep.joints)["add_m"] < 0.005


def test_a_wide_view_is_aligned_on_downscaled_images_with_the_same_result(episode_dir, panda):
    """`working_view` downscales only views wider than `max_view_width_px` (the image, or the
    crops `pixel_scale` stands for), with the pixel settings along; aligned at half the
    resolution, a wrong pose still lands on the robot's edges."""
    from ctrnetx.geometry.intrinsics import Intrinsics
    from ctrnetx.pipeline.outline import working_view

    hd = Intrinsics(900.0, 900.0, 639.5, 479.5, 1280, 960)
    intr, cfg = working_view(hd, OutlineConfig())
    assert (intr.width, intr.height) == (640, 480) and abs(intr.fx - 450.0) < 1e-9 and cfg.pixel_scale == 2.0
    assert working_view(hd, OutlineConfig(pixel_scale=1.0)) == (hd, OutlineConfig(pixel_scale=1.0))  # crops 320 px wide: as they are
    assert working_view(hd, OutlineConfig(max_view_width_px=0))[0] == hd

    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    T0 = _moved(T_true, 2.0, 0.04)
    before = episode_errors(T0, T_true, panda, ep.joints)
    T, record = align_outline(ep, panda, T0, OutlineConfig(bootstrap=0, max_view_width_px=ep.intrinsics.width / 2))
    after = episode_errors(T, T_true, panda, ep.joints)
    assert record["image_size"] == [ep.intrinsics.width // 2, ep.intrinsics.height // 2]
    assert record["kept"] and after["add_m"] < 0.3 * before["add_m"] and after["add_m"] < 0.012, (before, after)


def test_finer_renders_put_the_outline_on_the_robots_true_boundary(episode_dir, panda):
    """Against an image whose only edge is the robot's boundary drawn with sub-pixel accuracy (a
    render 8 times finer, averaged down), the outline samples at the true pose find their edge
    closer to where they predict it when taken from renders twice as fine as the image."""
    import cv2

    from ctrnetx.geometry.intrinsics import project_with_depth

    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    intr = ep.intrinsics
    aligner = OutlineAligner(panda, OutlineConfig(ignore_tool=False))
    try:
        q = ep.joints[0]
        aligner.renderer.set_joints(q)
        seg = aligner.renderer.render(intr.scaled(8), T_true, rgb=False).seg
        cover = cv2.resize((seg >= 0).astype(np.float32), (intr.width, intr.height), interpolation=cv2.INTER_AREA)
        image = np.repeat((40 + 180 * cover)[..., None], 3, axis=2).astype(np.uint8)
        grad = [image_gradient(image, 0.0)]
        misses = {}
        for ss in (1, 2):
            m, total = aligner._matches(T_true, q[None], grad, intr, 3.0, 3.0, 4.0, supersample=ss)
            assert len(m.points) > 0.8 * total > 50
            uv, _ = project_with_depth(T_true, intr.K, m.points)
            misses[ss] = np.median(np.abs(((m.targets - uv) * m.normals).sum(1)))
    finally:
        aligner.close()
    assert misses[2] < 0.8 * misses[1] and misses[2] < 0.3, misses


def _boundary_with_clutter(panda, ep, T_true, frames, seed=3):
    """Images of `frames` whose only edges are the robot's faint boundary at `T_true` and blobs
    of full contrast beside it (stray edges within the search radius)."""
    import cv2

    intr = ep.intrinsics
    rng = np.random.default_rng(seed)
    images = []
    probe = OutlineAligner(panda, OutlineConfig(ignore_tool=False))
    try:
        for f in frames:
            probe.renderer.set_joints(ep.joints[f])
            seg = probe.renderer.render(intr.scaled(4), T_true, rgb=False).seg
            cover = cv2.resize((seg >= 0).astype(np.float32), (intr.width, intr.height), interpolation=cv2.INTER_AREA)
            image = 100 + 50 * cover  # a faint boundary: stray edges of full contrast beat it where they are near
            ys, xs = np.nonzero(cv2.morphologyEx((cover > 0.5).astype(np.uint8), cv2.MORPH_GRADIENT, np.ones((3, 3), np.uint8)))
            for k in rng.choice(len(xs), size=min(len(xs), 60), replace=False):
                # a blob up to 6 px from the boundary, bright or dark
                centre = (int(xs[k] + rng.integers(-6, 7)), int(ys[k] + rng.integers(-6, 7)))
                cv2.circle(image, centre, int(rng.integers(2, 4)), float(rng.choice([0.0, 255.0])), -1)
            images.append(np.repeat(np.clip(image, 0, 255)[..., None], 3, axis=2).astype(np.uint8))
    finally:
        probe.close()
    return images


def _walked_px(T, T_true, K, X):
    """Mean image distance (px) between `X (N, 3)` projected under `T` and under `T_true`."""
    from ctrnetx.geometry.intrinsics import project_with_depth

    return float(np.linalg.norm(project_with_depth(T, K, X)[0] - project_with_depth(T_true, K, X)[0], axis=1).mean())


def test_a_single_frames_last_rounds_on_finer_renders_stay_on_the_true_boundary(episode_dir, panda):
    """A frame's fit started at the true pose, against an image whose only edge is the robot's
    boundary drawn with sub-pixel accuracy (a render 8 times finer, averaged down), without
    keypoints: with its last rounds on renders twice as fine as the image it walks less far from
    the truth than on the image's own pixels."""
    import cv2
    import torch

    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    intr = ep.intrinsics
    f = len(ep) // 2
    probe = OutlineAligner(panda, OutlineConfig(ignore_tool=False))
    try:
        probe.renderer.set_joints(ep.joints[f])
        seg = probe.renderer.render(intr.scaled(8), T_true, rgb=False).seg
    finally:
        probe.close()
    cover = cv2.resize((seg >= 0).astype(np.float32), (intr.width, intr.height), interpolation=cv2.INTER_AREA)
    image = np.repeat((40 + 180 * cover)[..., None], 3, axis=2).astype(np.uint8)
    points = panda.keypoints(torch.as_tensor(ep.joints[f : f + 1], dtype=torch.float64), "dream").numpy()[0]
    walked = {}
    for rounds in (0, 3):
        aligner = OutlineAligner(panda, OutlineConfig(ignore_tool=False, image_blur_px=0.0, frame_supersample_rounds=rounds, frame_keypoint_weight=0.0, frame_min_edge_gain=-1.0))
        try:
            T, record = aligner.align_frame(T_true, ep.joints[f], image, intr, np.zeros((0, 3)), np.zeros((0, 2)))
        finally:
            aligner.close()
        assert record["kept"]
        walked[rounds] = _walked_px(T, T_true, intr.K, points)
    assert walked[3] < 0.7 * walked[0], walked  # 0.028 against 0.088 px when written


def test_a_tighter_loss_in_the_fine_rounds_lets_stray_edges_pull_less(episode_dir, panda):
    """Against the robot's boundary plus blobs of clutter beside it (edges that disagree with the
    rest), the alignment started at the true pose walks less far when its last rounds use a
    tighter soft-L1 scale; with `fine=False` that scale is not used at all."""
    import torch

    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    intr = ep.intrinsics
    frames = [0, len(ep) // 2, len(ep) - 1]
    images = _boundary_with_clutter(panda, ep, T_true, frames)
    X = panda.keypoints(torch.as_tensor(ep.joints[frames], dtype=torch.float64), "dream").numpy().reshape(-1, 3)

    def walked(fine_loss: float, fine: bool) -> tuple[float, np.ndarray]:
        aligner = OutlineAligner(panda, OutlineConfig(ignore_tool=False, render_supersample=1, supersample_rounds=4, loss_scale_px=3.0, fine_loss_scale_px=fine_loss))
        try:
            T, _ = aligner.align(T_true, ep.joints[frames], images, intr, rounds=4, uncertainty=False, search_start_px=4.0, require_gain=False, fine=fine)
        finally:
            aligner.close()
        return _walked_px(T, T_true, intr.K, X), T

    tight, _ = walked(0.7, fine=True)
    loose, T_loose = walked(3.0, fine=True)
    _, T_unused = walked(0.7, fine=False)
    assert tight < 0.8 * loose, (tight, loose)
    np.testing.assert_allclose(T_unused, T_loose, atol=1e-9)


def test_a_single_frames_last_rounds_use_the_tighter_loss(episode_dir, panda):
    """A single frame's fit (outline and keypoints together) started at the true pose, against its
    faint boundary with clutter and keypoints detected 3 px off: its last rounds at the tighter
    soft-L1 scale walk less far than at the loose one, and with no such rounds the tight scale
    changes nothing."""
    import torch

    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    intr = ep.intrinsics
    f = len(ep) // 2
    image = _boundary_with_clutter(panda, ep, T_true, [f], seed=5)[0]
    from ctrnetx.geometry.intrinsics import project_with_depth

    points = panda.keypoints(torch.as_tensor(ep.joints[f : f + 1], dtype=torch.float64), "dream").numpy()[0]
    uv = project_with_depth(T_true, intr.K, points)[0] + np.random.default_rng(1).normal(0, 3.0, (len(points), 2))

    def walked(fine_loss: float, fine_rounds: int) -> tuple[float, np.ndarray]:
        aligner = OutlineAligner(panda, OutlineConfig(ignore_tool=False, loss_scale_px=3.0, fine_loss_scale_px=fine_loss, frame_fine_rounds=fine_rounds, frame_min_edge_gain=-1.0))
        try:
            T, record = aligner.align_frame(T_true, ep.joints[f], image, intr, points, uv)
        finally:
            aligner.close()
        assert record["kept"]
        return _walked_px(T, T_true, intr.K, points), T

    tight, _ = walked(0.7, 3)
    loose, T_loose = walked(3.0, 3)
    _, T_none = walked(0.7, 0)
    assert tight < 0.9 * loose, (tight, loose)  # 0.20 against 0.26 px when written
    np.testing.assert_allclose(T_none, T_loose, atol=1e-9)


def test_a_winning_keypoint_estimate_is_also_refined_from_its_brief_alignment(episode_dir, panda):
    """With `keypoint_start_from_brief`, a winning keypoint estimate's brief alignment (on fewer
    configurations than the episode's) is also refined on all of them (as any other winner is)
    and kept unless the alignment from the estimate itself reprojects clearly more of the
    detections; the keep rule still compares with the keypoint estimate: flat images keep
    nothing and give that estimate back."""
    ep = load_episode(episode_dir, panda.joint_names)
    T_true = np.asarray(load_ground_truth(episode_dir)["T_cam_base"])
    T0 = _moved(T_true, 0.5, 0.01)
    agreement = _true_keypoint_agreement(panda, ep, T_true)
    records = {}
    variants = {"off": {"keypoint_start_from_brief": False}, "on": {}, "margin below any gain": {"start_max_agreement_loss": -1.0}, "brief on all configurations": {"start_frames": 40}}
    for name, changes in variants.items():
        T, record = align_outline(ep, panda, T0, OutlineConfig(bootstrap=0, rounds=8, **{"start_frames": 4, **changes}), agreement)
        records[name] = record
        assert record["start"] == "keypoints" and record["kept"]
        assert episode_errors(T, T_true, panda, ep.joints)["add_m"] < 0.006
    assert records["off"]["full_alignment_from"] == "keypoint estimate" and "full_alignment_agreement" not in records["off"]
    # both alignments end on the robot and explain the detections alike: the brief one's wins
    assert records["on"]["full_alignment_from"] == "brief alignment of the start"
    both = records["on"]["full_alignment_agreement"]
    assert abs(both["keypoint estimate"] - both["brief alignment of the start"]) < 0.03
    # a margin no agreement can clear: the alignment from the estimate itself is kept
    assert records["margin below any gain"]["full_alignment_from"] == "keypoint estimate"
    # a brief alignment that saw every configuration already: nothing to refine it on
    assert 4 < len(distinct_configurations(ep.joints)) <= 40
    assert records["brief on all configurations"]["full_alignment_from"] == "keypoint estimate"
    assert "full_alignment_agreement" not in records["brief on all configurations"]
    # the shares before are the keypoint estimate's either way
    assert records["on"]["edge_share_before"] == records["off"]["edge_share_before"]
    frames = representative_frames(ep.joints, 40)
    flat = [np.full_like(img, 128) for img in episode_frames(ep, frames)]
    aligner = OutlineAligner(panda, OutlineConfig(bootstrap=0))
    try:
        T, record = aligner.align(T_true, ep.joints[frames], flat, ep.intrinsics, uncertainty=False, gain_over=T0)
    finally:
        aligner.close()
    assert not record["kept"] and np.array_equal(T, T0)
