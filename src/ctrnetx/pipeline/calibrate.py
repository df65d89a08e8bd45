"""Calibrate one episode: detect keypoints, decide visibility, solve PnP (batch or per frame).

Batch mode (the paper's): pool the selected keypoints of all frames into one robust PnP, since
`T_cam_base` is fixed. Single mode: one PnP per frame, combined robustly. Beyond the paper, the
first estimate re-selects keypoints: every keypoint whose projection falls in the frame and whose
detection agrees with it is used in a second solve. The uncertainty comes from the PnP Jacobian
and from a bootstrap over frames.
"""

from __future__ import annotations

import os
from dataclasses import asdict, dataclass, replace

import cv2
import numpy as np
import torch
from tqdm import tqdm

from ctrnetx.data.episode import Episode, load_episode, robot_ref_of
from ctrnetx.data.io import read_image, write_json
from ctrnetx.errors import InputError
from ctrnetx.eval.metrics import add_error, pose_errors
from ctrnetx.geometry.intrinsics import in_image, project_with_depth
from ctrnetx.geometry.pnp import PnPResult, refine_weighted, solve_pnp
from ctrnetx.models.keypoint_net import KeypointNet
from ctrnetx.models.store import load_model
from ctrnetx.pipeline.detect import Detections, RobotTrack, SearchConfig, ZoomConfig, detect_in_window, detect_zoomed, frame_batches, robot_missing, search_window
from ctrnetx.pipeline.visibility import VisibilityDecision, decide, parse_source
from ctrnetx.robot.model import Robot
from ctrnetx.robot.spec import load_robot

MODES = ("batch", "single")


@dataclass
class CalibrationConfig:
    mode: str = "batch"
    visibility: str = "builtin"
    decoder: str = "dark"
    # network input size relative to the model's training size (each side; 1: the training pixel
    # count at the image's aspect ratio). Larger inputs gave closer detections on panda_1 but a
    # worse keypoint estimate (docs/pipeline.md, where it starts): 1 stays the default
    detect_input_scale: float = 1.0
    # run the network at the input size times each of these and average the heatmaps before
    # decoding (multi-scale test-time detection, `detect._run_network`); (1.0,): one size. Each
    # scale costs a network pass of its pixel count. (1.0, 1.25, 1.5) detects closer (panda_1
    # 10.6 -> 7.5 px median, held-out frames 6.51 -> 5.48 px) but calibrates no better
    # (docs/detector.md): one size stays the default
    detect_scales: tuple[float, ...] = (1.0,)
    # detect again on a crop around a robot that spans less than this share of the image
    # (`detect.ZoomConfig`; the network was trained on robots spanning about 35-90 % of it); 0:
    # one pass. On far-camera episodes it brought the detections from 9.8 to 3.6 px (docs/benchmarks.md)
    detect_zoom_below: float = 0.4
    # ... and detect each batch of frames straight on the crop around the robot of the batch
    # before (a fixed camera's frames in time order, `detect.RobotTrack`; the first frame alone,
    # `detect.frame_batches`): one network pass per frame instead of two; frames whose crop does
    # not hold the robot get both passes
    detect_track: bool = True
    # where the first pass finds the robot (`ZoomConfig.min_keypoints`) in fewer than this share of
    # the frames, search for it on tiles `detect_search_zoom` times closer (`SearchConfig`) and
    # detect those frames again on the window it is found in; 0: no search (nor with one pass)
    detect_search_below: float = 0.25
    detect_search_zoom: float = 2.5
    part_threshold: float = 0.5
    confidence_threshold: float = 0.1  # chosen on tuning episodes (seeds 2001, 2002), not the benchmark sets
    reprojection_threshold: float = 0.04  # RANSAC / re-selection radius, fraction of the diagonal of the view the network saw (the image, or the crop of a second pass; tuned likewise)
    reselect: bool = True
    reselect_min_confidence: float = 0.1
    bootstrap: int = 30
    batch_size: int = 8
    refine: bool = False  # render-and-compare refinement against the predicted masks (slow)
    # align the robot's rendered outline with image edges after the keypoint PnP
    # (`pipeline.outline`): in batch mode the episode pose on all configurations, in single mode
    # each frame's pose on its outline and keypoints together; the tool's outline is left out
    # unless outline_ignore_tool is false
    outline: bool = True
    outline_rounds: int = 15
    outline_ignore_tool: bool = True
    # ... from the better of several starts (the keypoint estimate and depth-scaled variants,
    # `outline.choose_start`): a start far off in depth finds no edges to pull it back
    outline_starts: bool = True
    # ... one of them single mode's poses of a few frames combined (`_frames_start`)
    outline_frames_start: bool = True
    # render a configuration again only when the pose moved its last outline by more than this (px
    # at 320 px width; else re-project that render's outline points), `OutlineConfig.rerender_px`
    outline_rerender_px: float = 0.5
    # turned starts for the outline alignment (deg about the camera's x and y axes through the
    # robot's centre, both signs; `OutlineConfig.start_rotations_deg`); empty: depth-scaled starts only
    outline_start_rotations_deg: tuple[float, ...] = (4.0, 8.0)
    # the episode alignment is kept only when no less of its outline has an edge within this
    # radius (px at 320 px width) than at its start (`OutlineConfig.keep_within_px`)
    outline_keep_within_px: float = 1.0
    # ... and dropped (the keypoint estimate reported, the verdict doubtful) when its pose
    # reprojects within the RANSAC radius this share fewer of the detections the keypoint
    # estimate rests on than that estimate: the outline then fits a pose the keypoints
    # contradict. Over 51 episodes whose alignment was kept (panda_1 and 50 synthetic or shrunk
    # ones) the loss was at most 0.19 where it helped and 0.34-1.0 on the 8 it now drops, 7 of
    # which it had made worse (docs/error_budget.md)
    outline_max_agreement_loss: float = 0.3
    # ... except in a photograph (an episode of one configuration, where the keypoint
    # estimate is a PnP on one view's few detections and its own inliers are what it is judged
    # against): there the frame's own fit to its outline and keypoints together, single mode's
    # pose, is reported instead (the verdict stays doubtful; docs/pipeline.md, photographs). That
    # fit is also one of the outline's starts there, judged by its edges alone (`_frames_start`)
    outline_photo_frame_fit: bool = True
    # ... unless at least this share of its outline lies on edges within `outline_keep_within_px`
    # over at least 3 configurations: such an outline is trusted over the detections, in the
    # choice of the start too (`OutlineConfig.trusted_edge_share`; above 1: never)
    outline_trusted_edge_share: float = 0.95
    # the starts are compared by the share of their outline on edges within this radius (px at 320
    # px width; `OutlineConfig.start_judge_within_px`; 0: the final search radius) ...
    outline_start_judge_within_px: float = 1.0
    # batch: the outline's last `outline_supersample_rounds` rounds on renders
    # `outline_supersample` times finer than the image (`OutlineConfig.render_supersample`)
    outline_supersample: int = 2
    outline_supersample_rounds: int = 5
    # ... with this soft-L1 scale (px) of the point-to-edge distance (`OutlineConfig.fine_loss_scale_px`;
    # single mode's frame fits use it in their last rounds too)
    outline_fine_loss_scale_px: float = 0.7
    # when the keypoint estimate wins the start, its brief alignment is also refined on all
    # configurations, in the narrower search other winners get, and kept unless the alignment
    # from the estimate itself explains clearly more detections (`OutlineConfig.keypoint_start_from_brief`)
    outline_keypoint_start_from_brief: bool = True
    # single mode (and the batch start from single frames): a frame's fit is kept, and its
    # candidates compared, by the share of its outline with an edge within this radius (px at 320
    # px width; `OutlineConfig.frame_judge_within_px`); 0: within the final search radius (3 px)
    outline_frame_judge_within_px: float = 1.0
    # ... and the last this many of a frame's 8 fit rounds take its outline from renders
    # `outline_supersample` times finer than the image (`OutlineConfig.frame_supersample_rounds`;
    # off: better on synthetic episodes, worse on real footage, error budget)
    outline_frame_supersample_rounds: int = 0
    # single mode: a frame whose best fit has less than this share of its outline on edges within
    # `outline_frame_judge_within_px` is fitted again from each candidate moved to the episode
    # alignment's starts, and the highest share wins (`OutlineConfig.frame_wide_starts_below`;
    # the batch start from single frames does not use it); 0: never
    outline_frame_wide_starts_below: float = 0.0
    outline_frame_wide_starts_min_gain: float = 0.05  # ... by at least this much more of the share
    # single mode: each frame is also fitted from the pose of the frame before it (frames in time
    # order: a fixed camera, or one that moves little between frames), which wins with
    # outline_frame_track_min_gain more of the judged share, or with outline_frame_track_hold_share
    # of it where the frame's own fit moves the robot more than outline_frame_track_jump_m; a frame
    # without a PnP pose gets that fit where outline_frame_track_alone_edge_share of its outline
    # lies on edges within the final search radius (`OutlineConfig.frame_track`;
    # the batch start from single frames does not use it). Single-frame AUC on panda_1 55.7 ->
    # 85.7, 16 held-out synthetic episodes 52.7 -> 63.9 (docs/pipeline.md, frames in time order).
    # False: each frame independent of the others (the single frames of the paper's tables)
    outline_frame_track: bool = True
    outline_frame_track_min_gain: float = 0.02
    outline_frame_track_hold_share: float = 0.95
    outline_frame_track_jump_m: float = 0.1
    outline_frame_track_alone_edge_share: float = 0.6
    # ... and not fitted from the frame before's pose where that pose already puts the frame's
    # keypoints within this many px of the frame's own fit (a robot standing still; 0: never skipped)
    outline_frame_track_skip_within_px: float = 0.5
    # ... and after the pass forward in time a pass back, each frame also fitted from the pose of
    # the frame after it under the same rules (`OutlineConfig.frame_track_backward`). Model v18:
    # panda_1 85.7 -> 85.9, 16 held-out synthetic episodes 64.05 -> 64.22, 16 tuning 69.96 ->
    # 70.01; held-out syn_ep/4, where the forward track caught on late, with model v22 43.5 ->
    # 81.5 (docs/pipeline.md, the pass back)
    outline_frame_track_backward: bool = True
    refine_steps: int = 100  # its optimiser steps
    # Where the detector places surface keypoints: 1 = on the mesh, < 1 = pulled towards the link's
    # centroid (`Robot.keypoints`). None: the model's measured value (MODEL.geometry.json), else 1.
    keypoint_shrink: float | None = None
    # Its uncertainty (1 sigma, the spread of the best factor over the tuning episodes); the pose's
    # sensitivity to it enters the reported uncertainty. None: the model's measured value, else 0.
    keypoint_shrink_std: float | None = None
    # verdict: "good" below both, "usable" below doubtful_*, else "doubtful" (translation m, rotation deg)
    verdict_good_m: float = 0.02
    verdict_good_deg: float = 3.0
    verdict_doubtful_m: float = 0.05
    verdict_doubtful_deg: float = 10.0
    verdict_min_frame_share: float = 0.3  # fewer frames with used keypoints than this share: doubtful
    # single mode, per frame: "doubtful" when the keypoints its pose rests on have a lower mean
    # confidence, or (with the outline) less of its rendered outline lies on image edges, else
    # "usable"; chosen on the tuning episodes (seeds 6001 / 6002, model v9), docs/error_budget.md
    frame_doubtful_confidence: float = 0.3
    frame_doubtful_edge_share: float = 0.6
    # ... or when its pose puts the robot's keypoints further (mean distance, m) from where the
    # robust mean of the poses of the frames that pass the two cues above (of all frames' poses
    # when fewer than 3 pass) puts them: the camera is taken as fixed, so a frame that disagrees
    # with the others is wrong (needs 3 frames with a pose; 0 = off). Chosen on the tuning
    # episodes (model v11, `bench/frame_verdicts.py`)
    frame_doubtful_consensus_m: float = 0.08
    # ... except that a frame whose pose is the fit from the pose of the frame before it (the
    # track), where that frame is usable and at least this share of the frame's rendered outline
    # lies on image edges, is not doubtful for the confidence of its keypoints (or for resting on
    # none): its evidence is the frame before's keypoints and its own outline. Over 24 episodes
    # (panda_1, its windows, tuning and held-out synthetic ones) none of the 107 frames more than
    # 100 mm off that took the tracked fit passed (0.8-0.98 alike); panda_1's 91 close-up and
    # wrist frames did (docs/pipeline.md, frames in time order). 1.01: never
    frame_tracked_usable_edge_share: float = 0.95
    # single mode with the outline: each frame's pose is also solved without the keypoints of the
    # part the tool is mounted on (`Robot.tool_part`; a foreign tool hides or changes what is
    # around them), both candidates are fitted to the frame's outline, and the one with more of
    # its outline on image edges is kept (docs/pipeline.md, single frames)
    frame_without_tool_part: bool = True
    # batch mode: the reported 1-sigma is at least this (translation m, rotation deg). `calibrate
    # --adapt` sets it to the starting model's 1-sigma for the episode: the adapted model learnt its
    # keypoints from that model's pose, so they agree with it by construction and their spread
    # cannot measure its error (on panda_1 the adapted keypoints alone reported 1.3 mm against a
    # 9.9 mm error)
    sigma_floor_translation_m: float = 0.0
    sigma_floor_rotation_deg: float = 0.0
    # batch mode: a pose the evidence was derived from (T_cam_base, 16 floats, row-major, m). The
    # reported 1-sigma is at least the floor above plus how far the result moved from it
    # (translation m, rotation deg): `calibrate --adapt` sets the starting model's pose, which the
    # adapted model learnt from, so a move away from it is error that the adapted keypoints,
    # agreeing with each other, cannot see. The two add, not in quadrature: on held-out
    # syn_shift/2 the adapted pose moved 28 mm straight on along the start's own 23 mm error (to
    # 51 mm), with the adapted keypoints reporting 13.5 mm
    sigma_reference_pose: tuple[float, ...] | None = None


@dataclass
class Calibration:
    """The result of calibrating an episode of T frames with K keypoints.

    `T_cam_base (4, 4)` or None; `summary` (the JSON's top-level fields); `image_names (T,)`;
    the detections it rests on (`uv (T, K, 2)` px, `confidence (T, K)`); the visibility decision
    (`visibility.part_prob (T, P)`, `part_visible (T, P)`, `keypoint_ok (T, K)`: selected); `used
    (T, K)`: the keypoints the final pose rests on; single mode: `T_frames` (T,) per-frame poses or
    None with `reasons`, `frame_verdicts` (T,) (`frame_verdict`, None without a pose) and
    `frame_sources` (T,), which candidate's keypoints each pose rests on (`_frame_candidates`).
    `frame_records()` builds the per-frame JSON when it is written."""

    T_cam_base: np.ndarray | None
    summary: dict
    image_names: list[str]
    uv: np.ndarray
    confidence: np.ndarray
    visibility: VisibilityDecision
    used: np.ndarray
    T_frames: list[np.ndarray | None] | None = None
    reasons: list[str | None] | None = None
    frame_verdicts: list[dict | None] | None = None
    frame_sources: list[str | None] | None = None

    def frame_records(self) -> list[dict]:
        """One JSON record per frame: image, keypoints, confidences, part visibility, which
        keypoints were selected and used, and (single mode) the frame's pose or the reason for none."""
        vis = self.visibility
        records = []
        for i, name in enumerate(self.image_names):
            rec = {
                "image": name,
                "keypoints": np.round(self.uv[i], 3).tolist(),
                "confidence": np.round(self.confidence[i], 4).tolist(),
                "visibility": {p: {"probability": round(float(vis.part_prob[i, j]), 4), "visible": bool(vis.part_visible[i, j])} for j, p in enumerate(vis.part_names)},
                "selected": vis.keypoint_ok[i].tolist(),
                "used": self.used[i].tolist(),
            }
            if self.T_frames is not None:
                rec["T_cam_base"] = self.T_frames[i].tolist() if self.T_frames[i] is not None else None
                if self.T_frames[i] is None:
                    rec["reason"] = self.reasons[i]
                else:
                    if self.frame_sources is not None and self.frame_sources[i] is not None:
                        rec["keypoints_from"] = self.frame_sources[i]
                    if self.frame_verdicts is not None and self.frame_verdicts[i] is not None:
                        rec["verdict"] = self.frame_verdicts[i]
            records.append(rec)
        return records


def _in_frame(uv: np.ndarray, z: np.ndarray, w: int, h: int) -> np.ndarray:
    return in_image(uv, w, h, z)


def run_detection(model: KeypointNet, episode: Episode, cfg: CalibrationConfig, progress: bool = True, part_classifier=None) -> Detections:
    """Detect keypoints on every frame, checking each image against the intrinsics.

    With `part_classifier` (a CLIP part classifier), its probabilities replace the network's
    part head, reordered to the network's part names (parts it does not know count as visible).
    """
    n = len(episode)
    bar = tqdm(total=n, desc="detect", unit="frame", disable=None if progress else True)
    try:
        return _detect_all(model, episode, cfg, bar, part_classifier)
    except InputError:
        bar.leave = False  # erase the bar so the error stays one line
        raise
    finally:
        bar.close()


def zoom_config(cfg: CalibrationConfig) -> ZoomConfig | None:
    """The second detection pass `cfg` asks for (`detect_zoom_below`), None for one pass."""
    return ZoomConfig(below=cfg.detect_zoom_below, min_confidence=cfg.confidence_threshold) if cfg.detect_zoom_below > 0 else None


def search_config(cfg: CalibrationConfig) -> SearchConfig | None:
    """The search for a robot the first pass misses that `cfg` asks for (`detect_search_below`,
    `detect_search_zoom`; only with the second pass), None for none."""
    if zoom_config(cfg) is None or cfg.detect_search_below <= 0 or cfg.detect_search_zoom <= 0:
        return None
    return SearchConfig(zoom=cfg.detect_search_zoom, min_confidence=cfg.confidence_threshold)


def _detect_all(model: KeypointNet, episode: Episode, cfg: CalibrationConfig, bar, part_classifier=None) -> Detections:
    intr = episode.intrinsics
    parts = []
    n = len(episode)
    track = RobotTrack() if cfg.detect_track and zoom_config(cfg) is not None else None  # no second pass, nothing to track
    for frames in frame_batches(n, cfg.batch_size, track is not None):
        imgs = []
        for i in frames:
            img = read_image(episode.image_path(i))
            if img.shape[1] != intr.width or img.shape[0] != intr.height:
                raise InputError(
                    f"image {episode.image_names[i]} is {img.shape[1]}x{img.shape[0]} but camera.json says "
                    f"{intr.width}x{intr.height}; fix camera.json or the images"
                )
            imgs.append(img)
        d = detect_zoomed(model, imgs, cfg.decoder, cfg.detect_input_scale, zoom_config(cfg), track, tuple(cfg.detect_scales))
        if part_classifier is not None:
            prob = part_classifier.predict(imgs)
            names = part_classifier.cfg.part_names
            d.part_prob = np.stack([prob[:, names.index(p)] if p in names else np.ones(len(imgs)) for p in model.cfg.part_names], 1)
        parts.append(d)
        bar.update(len(imgs))
    fields = ("uv", "confidence", "part_prob", "mask_prob", "zoomed")
    det = Detections(*(np.concatenate([getattr(d, f) for d in parts]) for f in fields), windows=np.concatenate([d.windows for d in parts]))
    search = search_config(cfg)
    if search is not None:
        part_prob = det.part_prob.copy()
        _search_missing_robot(model, episode, det, cfg, zoom_config(cfg), search, bar)
        if part_classifier is not None:
            det.part_prob = part_prob  # the classifier's, on the full images
    return det


def _search_missing_robot(model: KeypointNet, episode: Episode, det: Detections, cfg: CalibrationConfig, zoom: ZoomConfig, search: SearchConfig, bar) -> None:
    """Where the first pass finds the robot in too few frames (`cfg.detect_search_below`), search
    for it (`SearchConfig`) on the frames it missed and detect them again on the window found;
    in place, `det.search_window` set when found."""
    missing = np.nonzero(robot_missing(det, zoom))[0]
    if len(missing) == 0 or 1.0 - len(missing) / len(det.uv) >= cfg.detect_search_below:
        return
    sample = np.unique(np.linspace(0, len(missing) - 1, min(search.sample_frames, len(missing))).round().astype(int))
    bar.set_postfix_str("searching for a small robot")
    window = search_window(model, [read_image(episode.image_path(int(missing[j]))) for j in sample], search, zoom, cfg.decoder, cfg.detect_input_scale)
    if window is None:
        return
    det.search_window = window
    for start in range(0, len(missing), cfg.batch_size):
        frames = [int(i) for i in missing[start : start + cfg.batch_size]]
        detect_in_window(model, [read_image(episode.image_path(i)) for i in frames], det, frames, window, zoom.min_keypoints, zoom.min_confidence, cfg.decoder, cfg.detect_input_scale, tuple(cfg.detect_scales))


def _solve_pooled(kp3d, uv, conf, use, K, dist, thr_px) -> PnPResult:
    return solve_pnp(kp3d[use], uv[use], K, conf[use], dist, reprojection_threshold_px=thr_px)


def _solve_and_reselect(kp3d, uv, conf, use, K, dist, w, h, thr_px, cfg: CalibrationConfig) -> tuple[PnPResult, np.ndarray]:
    """PnP on the keypoints `use` selects, then (with `cfg.reselect`) once more on those whose
    detection lies within `thr_px` of its projection under the first answer. Works on one frame
    (`kp3d (K, 3)`, `uv (K, 2)`, `use (K,)`) or an episode pooled (`(T, K, ...)`). Returns the
    result and the selection it was solved on."""
    result = _solve_pooled(kp3d, uv, conf, use, K, dist, thr_px)
    if result.ok and cfg.reselect:
        use2 = _reselect(result.T_cam_obj, kp3d, uv, conf, K, w, h, thr_px, cfg.reselect_min_confidence, dist)
        r2 = _solve_pooled(kp3d, uv, conf, use2, K, dist, thr_px)
        if r2.ok:
            return r2, use2
    return result, use


def _reselect(T, kp3d, uv, conf, K, w, h, radius_px, min_conf, dist=None) -> np.ndarray:
    proj, z = project_with_depth(T, K, kp3d, dist)
    close = np.linalg.norm(proj - uv, axis=-1) < radius_px
    return _in_frame(proj, z, w, h) & close & (conf >= min_conf)


def _rotation_mean(Rs: np.ndarray) -> np.ndarray:
    U, _, Vt = np.linalg.svd(Rs.sum(0))
    R = U @ Vt
    if np.linalg.det(R) < 0:
        U[:, -1] *= -1
        R = U @ Vt
    return R


def combine_poses(Ts: list[np.ndarray]) -> np.ndarray:
    """Robust combination of per-frame `T_cam_base`: frames whose translation lies within 3 MADs
    (at least 1 cm) of the median, then the mean translation and chordal mean rotation."""
    t = np.stack([T[:3, 3] for T in Ts])
    med = np.median(t, 0)
    d = np.linalg.norm(t - med, axis=1)
    mad = max(np.median(d), 0.01 / 3)
    keep = d <= 3 * mad
    R = _rotation_mean(np.stack([T[:3, :3] for T, k in zip(Ts, keep) if k]))
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = t[keep].mean(0)
    return T


def _bootstrap(T, kp3d, uv, conf, used, K, dist, n, by: str, seed=0) -> tuple[float, float] | None:
    """Spread (translation m, rotation deg; square root of the covariance trace) of the batch
    estimate when the used observations are resampled in clusters: `by="frame"` draws frames with
    replacement, `by="keypoint"` draws keypoint types (columns of `used (T, K)`). Errors that a
    keypoint type shares over the whole episode (a detector bias) move every observation of it
    together, so only the keypoint bootstrap sees them. None when there are fewer than 3 clusters."""
    axis = 0 if by == "frame" else 1
    clusters = np.nonzero(used.any(1 - axis))[0]
    if n <= 0 or len(clusters) < 3:
        return None
    rng = np.random.default_rng(seed)
    rvec0 = cv2.Rodrigues(T[:3, :3])[0].reshape(3)
    obj, img, w0 = kp3d[used], uv[used], conf[used]
    member = np.nonzero(used)[axis]  # cluster index of each used observation
    ts, rs = [], []
    for _ in range(n):
        counts = np.bincount(rng.choice(clusters, size=len(clusters), replace=True), minlength=used.shape[axis])
        w = w0 * counts[member]
        keep = w > 0
        if keep.sum() < 6:
            continue
        rv, tv, _, _ = refine_weighted(obj[keep], img[keep], K, rvec0, T[:3, 3], w[keep], dist, iterations=10)
        ts.append(tv)
        rs.append(rv)
    if len(ts) < 3:
        return None
    ts, rs = np.array(ts), np.array(rs)
    return float(np.sqrt(np.trace(np.cov(ts.T)))), float(np.degrees(np.sqrt(np.trace(np.cov(rs.T)))))


def _shrink_sensitivity(T, kp3d_lo, kp3d_hi, uv, conf, used, K, dist) -> tuple[float, float]:
    """Half the change (translation m, rotation deg) of the batch estimate between keypoints
    shrunk by `shrink - std` and `shrink + std`: the pose error one sigma of the shrink factor causes."""
    rvec0 = cv2.Rodrigues(T[:3, :3])[0].reshape(3)
    sols = [refine_weighted(p[used], uv[used], K, rvec0, T[:3, 3], conf[used], dist, iterations=10) for p in (kp3d_lo, kp3d_hi)]
    (r1, t1, _, _), (r2, t2, _, _) = sols
    angle = _angle_deg(cv2.Rodrigues(r1)[0], cv2.Rodrigues(r2)[0])
    return float(0.5 * np.linalg.norm(t1 - t2)), 0.5 * angle


def _angle_deg(R_a: np.ndarray, R_b: np.ndarray) -> float:
    """Geodesic angle between two rotation matrices `(3, 3)`, in degrees."""
    return float(np.degrees(np.arccos(np.clip((np.trace(R_a.T @ R_b) - 1) / 2, -1.0, 1.0))))


def uncertainty(result: PnPResult, T, kp3d, uv, conf, used, K, dist, samples: int, shrink_points: tuple[np.ndarray, np.ndarray] | None = None) -> dict:
    """1-sigma of the batch estimate: the PnP Jacobian's (independent pixel noise only), a frame
    bootstrap, a keypoint-type bootstrap and, with `shrink_points` (the keypoints at shrink -/+ its
    std), the pose's sensitivity to the keypoint shrink factor; `sigma_*` combines the last three
    in quadrature (falling back to the Jacobian's when none can be drawn) and is the figure to report."""
    out = {"std_translation_m": result.std_translation_m(), "std_rotation_deg": result.std_rotation_deg()}
    frame = _bootstrap(T, kp3d, uv, conf, used, K, dist, samples, "frame")
    kind = _bootstrap(T, kp3d, uv, conf, used, K, dist, samples, "keypoint", seed=1)
    if frame:
        out["bootstrap_std_translation_m"], out["bootstrap_std_rotation_deg"] = frame
    if kind:
        out["keypoint_bootstrap_std_translation_m"], out["keypoint_bootstrap_std_rotation_deg"] = kind
    shrink = _shrink_sensitivity(T, *shrink_points, uv, conf, used, K, dist) if shrink_points is not None else None
    if shrink:
        out["keypoint_shrink_translation_m"], out["keypoint_shrink_rotation_deg"] = shrink
    parts = [b for b in (frame, kind, shrink) if b]
    if parts:
        out["sigma_translation_m"] = float(np.sqrt(sum(b[0] ** 2 for b in parts)))
        out["sigma_rotation_deg"] = float(np.sqrt(sum(b[1] ** 2 for b in parts)))
        out["bootstrap_samples"] = int(samples)
    else:
        out["sigma_translation_m"], out["sigma_rotation_deg"] = out["std_translation_m"], out["std_rotation_deg"]
    return out


def apply_sigma_floor(unc: dict, translation_m: float, rotation_deg: float) -> None:
    """Raise the reported 1-sigma in `unc` (an `uncertainty` dict) to at least the floor, keeping
    the figures the evidence gave as `evidence_sigma_*`; nothing when both floors are 0."""
    if translation_m <= 0 and rotation_deg <= 0:
        return
    unc["evidence_sigma_translation_m"], unc["evidence_sigma_rotation_deg"] = unc["sigma_translation_m"], unc["sigma_rotation_deg"]
    unc["sigma_floor_translation_m"], unc["sigma_floor_rotation_deg"] = float(translation_m), float(rotation_deg)
    if translation_m > unc["sigma_translation_m"] or rotation_deg > unc["sigma_rotation_deg"]:
        unc["sigma_translation_m"] = float(max(unc["sigma_translation_m"], translation_m))
        unc["sigma_rotation_deg"] = float(max(unc["sigma_rotation_deg"], rotation_deg))
        unc["sigma_source"] = "floor"


def verdict(summary: dict, cfg: CalibrationConfig) -> dict:
    """`{"label": "good" | "usable" | "doubtful", "reasons": [...]}` from a batch summary: the
    reported 1-sigma (translation and rotation) against the thresholds in `cfg`, the share of
    frames whose keypoints the estimate rests on, and whether the outline alignment contradicted
    the keypoints or found few edges."""
    unc = summary.get("uncertainty", {})
    t = unc.get("sigma_translation_m", float("nan"))
    r = unc.get("sigma_rotation_deg", float("nan"))
    share = summary["frames_used"] / max(1, summary["frames_total"])
    reasons, label = [], "good"
    if not np.isfinite(t) or t > cfg.verdict_doubtful_m or not np.isfinite(r) or r > cfg.verdict_doubtful_deg:
        label = "doubtful"
        reasons.append(f"the evidence disagrees with itself: 1-sigma {1000 * t:.0f} mm / {r:.1f} deg (doubtful above {1000 * cfg.verdict_doubtful_m:.0f} mm or {cfg.verdict_doubtful_deg:g} deg)")
    elif t > cfg.verdict_good_m or r > cfg.verdict_good_deg:
        label = "usable"
        reasons.append(f"1-sigma {1000 * t:.0f} mm / {r:.1f} deg (good below {1000 * cfg.verdict_good_m:.0f} mm and {cfg.verdict_good_deg:g} deg)")
    if reasons and unc.get("sigma_source") == "moved":
        reasons.append(f"the pose moved {1000 * unc['moved_from_reference_m']:.0f} mm / {unc['moved_from_reference_deg']:.1f} deg from the one the keypoint model was adapted to, "
                       "which the adapted keypoints cannot see")
    if share < cfg.verdict_min_frame_share:
        label = "doubtful"
        reasons.append(f"only {summary['frames_used']} of {summary['frames_total']} frames have keypoints the estimate agrees with")
    outline = summary.get("outline")
    if outline and outline.get("contradicts_keypoints"):
        label = "doubtful"
        reported = "the frame's own fit to both is reported" if outline.get("reported") == "frame fit" else "the keypoint estimate is reported"
        reasons.append(f"the robot's outline fits a pose that only {100 * outline['keypoint_agreement_after']:.0f} % of the keypoints the estimate rests on agree with "
                       f"(the keypoint estimate: {100 * outline['keypoint_agreement_before']:.0f} %): the two cues disagree, {reported}")
    if outline and outline.get("trusted_over_keypoints"):
        label = "usable" if label == "good" else label
        reasons.append(f"only {100 * outline['keypoint_agreement_after']:.0f} % of the keypoints the estimate rests on agree with the robot's outline "
                       f"(the keypoint estimate: {100 * outline['keypoint_agreement_before']:.0f} %); the outline is reported: "
                       f"{100 * outline['edge_share_within_keep_px_after']:.0f} % of it lies on image edges in {outline['frames']} joint configurations")
    if outline and outline["kept"] and outline["edge_share_after"] < outline["min_edge_share"]:
        label = "doubtful"
        reasons.append(f"only {100 * outline['edge_share_after']:.0f} % of the robot's rendered outline lies on image edges (doubtful below {100 * outline['min_edge_share']:.0f} %)")
    if not reasons:
        evidence = f"{summary['keypoints_used']} keypoints in {summary['frames_used']} frames"
        if unc.get("sigma_source") == "outline":
            evidence += f" and the robot's outline in {outline['frames']} joint configurations"
        if unc.get("sigma_source") == "floor":
            evidence = "the pose the keypoint model was adapted to (its keypoints agree with it by construction)"
        if unc.get("sigma_source") == "moved":
            evidence = f"the starting model's 1-sigma plus how far the pose moved from the one the keypoint model was adapted to ({1000 * unc['moved_from_reference_m']:.0f} mm, {unc['moved_from_reference_deg']:.1f} deg)"
        reasons.append(f"1-sigma {1000 * t:.0f} mm / {r:.1f} deg from {evidence}")
    return {"label": label, "reasons": reasons}


def frame_verdict(confidence: float, edge_share: float | None, cfg: CalibrationConfig, consensus_m: float | None = None, tracked_from_usable: bool = False) -> dict:
    """A single frame's pose: `{"label": "usable" | "doubtful", "reasons": [...], ...}` from the
    mean confidence of the keypoints it rests on, the share of its rendered outline on image
    edges (None: not measured, the outline is off) and how far (m) its pose puts the robot's
    keypoints from where the episode's other frames put them (`consensus_distances`; None: too
    few frames with a pose). There is no "good": among the frames that pass, no cue separates the
    precise from the rest (`bench/frame_verdicts.py`). A NaN confidence: the pose rests on no
    keypoints (the frame before's pose fitted to this frame's outline, `TRACKED_LABEL`).
    `tracked_from_usable`: the pose is the fit from the pose of the frame before (or, on the
    pass back, after), which is usable; with at least `cfg.frame_tracked_usable_edge_share` of
    the outline on edges the keypoints' confidence is then not held against it (`carried_from_frame_before` in the record)."""
    reasons = []
    # the frame before's keypoints and this frame's outline hold a carried pose: its own keypoints' confidence is not read
    carried = tracked_from_usable and edge_share is not None and edge_share >= cfg.frame_tracked_usable_edge_share
    if carried:
        pass
    elif not np.isfinite(confidence):
        reasons.append("it rests on no keypoints (no PnP pose: a neighbouring frame's pose fitted to this frame's outline)")
    elif confidence < cfg.frame_doubtful_confidence:
        reasons.append(f"the keypoints it rests on have a mean confidence of {confidence:.2f} (doubtful below {cfg.frame_doubtful_confidence:g})")
    if edge_share is not None and edge_share < cfg.frame_doubtful_edge_share:
        reasons.append(f"{100 * edge_share:.0f} % of the robot's rendered outline lies on image edges (doubtful below {100 * cfg.frame_doubtful_edge_share:.0f} %)")
    if consensus_m is not None and cfg.frame_doubtful_consensus_m > 0 and consensus_m > cfg.frame_doubtful_consensus_m:
        reasons.append(f"its pose puts the robot {1000 * consensus_m:.0f} mm from where the other frames' poses put it (doubtful above {1000 * cfg.frame_doubtful_consensus_m:.0f} mm; the camera is taken as fixed)")
    record = {"label": "doubtful" if reasons else "usable", "reasons": reasons, "confidence": round(float(confidence), 4) if np.isfinite(confidence) else None}
    if carried:
        record["carried_from_frame_before"] = True
    if edge_share is not None:
        record["edge_share"] = round(float(edge_share), 4)
    if consensus_m is not None:
        record["consensus_m"] = round(float(consensus_m), 4)
    return record


def _chained_frame_verdicts(T_frames: list, conf: list[float], shares: list, consensus: list, sources: dict[int, int], cfg: CalibrationConfig) -> list[dict | None]:
    """`frame_verdict` of every frame with a pose; a frame in `sources` (its pose is the track's
    fit from the pose of frame `sources[i]`, the one before or after it) is `tracked_from_usable`
    where that frame's verdict is usable. A frame is usable through the track only along a chain
    that starts at a frame usable on its own: the verdicts without the track first, then from
    each usable frame to the frames carried from it, each judged again once."""
    verdicts = [None if T is None else frame_verdict(conf[i], shares[i], cfg, consensus[i]) for i, T in enumerate(T_frames)]
    carried_from: dict[int, list[int]] = {}
    for i, near in sources.items():
        carried_from.setdefault(near, []).append(i)
    todo = [i for i, v in enumerate(verdicts) if v is not None and v["label"] == "usable"]
    carried: set[int] = set()
    while todo:
        for i in carried_from.get(todo.pop(), ()):
            if verdicts[i] is not None and i not in carried:
                carried.add(i)
                was_usable = verdicts[i]["label"] == "usable"  # already in todo
                verdicts[i] = frame_verdict(conf[i], shares[i], cfg, consensus[i], tracked_from_usable=True)
                if verdicts[i]["label"] == "usable" and not was_usable:
                    todo.append(i)
    return verdicts


def _track_sources(track: dict) -> dict[int, int]:
    """Frame -> the frame its tracked pose started from, from `align_frames`' track record (empty without the track)."""
    return dict(zip(track.get("won_frames", ()), track.get("won_from", ())))


MIN_CONSENSUS_FRAMES = 3  # frame poses needed before a frame is compared with the others


def consensus_distances(T_frames: list[np.ndarray | None], kp3d: np.ndarray, trusted: list[bool]) -> list[float | None]:
    """Per frame with a pose, the mean distance (m) between its robot keypoints `kp3d[i] (K, 3)`
    (base frame) placed by its own pose and by `combine_poses` of the `trusted` frames' poses (of
    all frames' poses when fewer than `MIN_CONSENSUS_FRAMES` trusted ones have one); None for
    frames without a pose, and for all when fewer than `MIN_CONSENSUS_FRAMES` have one."""
    posed = [T for T in T_frames if T is not None]
    chosen = [T for T, ok in zip(T_frames, trusted) if T is not None and ok]
    if len(posed) < MIN_CONSENSUS_FRAMES:
        return [None] * len(T_frames)
    T_all = combine_poses(chosen if len(chosen) >= MIN_CONSENSUS_FRAMES else posed)
    return [None if T is None else add_error(T, T_all, pts) for T, pts in zip(T_frames, kp3d)]


def resolve_config(cfg: CalibrationConfig, model: KeypointNet) -> CalibrationConfig:
    """`cfg` with the settings left to the model (`keypoint_shrink=None`) filled in from the
    model's measured geometry (`load_model` attaches it), 1.0 when it has none."""
    geometry = getattr(model, "geometry", {})
    if cfg.keypoint_shrink is None:
        cfg = replace(cfg, keypoint_shrink=float(geometry.get("keypoint_shrink", 1.0)))
    if cfg.keypoint_shrink_std is None:
        cfg = replace(cfg, keypoint_shrink_std=float(geometry.get("keypoint_shrink_std", 0.0)))
    return cfg


def calibrate(episode: Episode, robot: Robot, model: KeypointNet, cfg: CalibrationConfig, progress: bool = True) -> Calibration:
    """Estimate `T_cam_base` for an episode (see the module docstring)."""
    return calibrate_and_detections(episode, robot, model, cfg, progress)[0]


def calibrate_and_detections(episode: Episode, robot: Robot, model: KeypointNet, cfg: CalibrationConfig, progress: bool = True) -> tuple[Calibration, Detections]:
    """`calibrate`, also returning the detections it rests on (for checks against other poses)."""
    cfg = resolve_config(cfg, model)
    if cfg.mode not in MODES:
        raise InputError(f"unknown mode '{cfg.mode}': use batch or single")
    if not cfg.detect_scales or not all(0.25 <= float(s) <= 4.0 for s in cfg.detect_scales):
        raise InputError(f"setting detect_scales must be a list of network input scales between 0.25 and 4, got {list(cfg.detect_scales)}")
    source, adapters = parse_source(cfg.visibility)
    classifier = None
    if source == "clip":
        from ctrnetx.models.clip_visibility import load_classifier

        classifier = load_classifier(None, adapters)
        unknown = [p for p in classifier.cfg.part_names if p not in robot.part_names]
        if unknown:
            raise InputError(f"the CLIP adapters classify parts {unknown} that robot '{robot.name}' does not have")
    if model.cfg.keypoint_set not in robot.keypoint_set_names:
        raise InputError(f"the model predicts keypoint set '{model.cfg.keypoint_set}', which robot '{robot.name}' does not define")
    kps = robot.keypoint_set(model.cfg.keypoint_set)
    if list(kps.names) != list(model.cfg.keypoint_names):
        raise InputError(f"the model was trained for other keypoints than robot '{robot.name}' defines in set '{kps.name}'; use a model trained for this robot")
    det = run_detection(model, episode, cfg, progress, classifier)
    thresholds = None
    if classifier is not None and classifier.cfg.thresholds:
        by_part = dict(zip(classifier.cfg.part_names, classifier.cfg.thresholds))
        thresholds = [by_part.get(p, 0.0) for p in model.cfg.part_names]
    cal = calibrate_from_detections(episode, robot, kps.name, list(model.cfg.part_names), det, cfg, thresholds, progress)
    cal.summary["frames_zoomed"] = int(det.zoomed.sum()) if det.zoomed is not None else 0  # detected again on a crop around a small robot
    cal.summary["search_window"] = list(det.search_window) if det.search_window is not None else None  # (x0, y0, w, h) px where a search found a robot the first pass missed
    if cfg.refine and cal.T_cam_base is not None:
        from ctrnetx.pipeline.refine import RefineConfig, refine_pose

        T, record = refine_pose(robot, cal.T_cam_base, episode.joints, det.mask_prob, episode.intrinsics, RefineConfig(iterations=cfg.refine_steps), keypoints=used_keypoints(cal, robot, kps.name, episode.joints, det))
        cal.summary["refine"] = {**record, "T_cam_base_before": cal.T_cam_base.tolist()}
        cal.T_cam_base = T
    return cal, det


def calibrate_from_detections(episode: Episode, robot: Robot, keypoint_set: str, part_names: list[str], det: Detections, cfg: CalibrationConfig, part_thresholds: list[float] | None = None, progress: bool = False) -> Calibration:
    """The geometric half of `calibrate`: visibility decisions, PnP, re-selection, uncertainty.

    `part_thresholds` (one per part) override `cfg.part_threshold` (CLIP adapters carry their own);
    `progress`: a progress bar for the per-frame outline alignment of single mode.
    """
    source, _ = parse_source(cfg.visibility)
    kps = robot.keypoint_set(keypoint_set)
    intr = episode.intrinsics
    K = intr.K
    dist = episode.distortion
    w, h = intr.width, intr.height
    view_px = det.view_diagonal(w, h, cfg.confidence_threshold)  # of the view the network saw (the image, or crops)
    thr = cfg.reprojection_threshold * view_px  # a small robot's detections err in fewer image pixels
    px_scale = outline_pixel_scale(view_px, w, h)
    shrink = 1.0 if cfg.keypoint_shrink is None else float(cfg.keypoint_shrink)
    kp3d = robot.keypoints(torch.as_tensor(episode.joints, dtype=torch.float64), kps.name, shrink=shrink).numpy()
    thr_parts = part_thresholds if part_thresholds is not None else cfg.part_threshold
    vis = decide(source, part_names, det.part_prob, list(kps.parts), det.confidence, thr_parts, cfg.confidence_threshold)
    T_frames: list[np.ndarray | None] = [None] * len(episode)
    reasons: list[str | None] = [None] * len(episode)
    frame_verdicts: list[dict | None] | None = None
    frame_sources: list[str | None] | None = None
    used = np.zeros_like(vis.keypoint_ok)
    summary: dict = {"mode": cfg.mode, "visibility": cfg.visibility, "decoder": cfg.decoder, "keypoint_shrink": shrink}
    T_final: np.ndarray | None = None
    result: PnPResult | None = None
    if cfg.mode == "batch":
        result, use = _solve_and_reselect(kp3d, det.uv, det.confidence, vis.keypoint_ok, K, dist, w, h, thr, cfg)
        if result.ok:
            T_final = result.T_cam_obj
            summary["ransac_fallback"] = bool(result.extras.get("ransac_fallback", False))  # no consensus: solved on all points
            used = _used_mask(use, result.inliers)
            shrink_points = None
            if cfg.keypoint_shrink_std:
                q = torch.as_tensor(episode.joints, dtype=torch.float64)
                shrink_points = tuple(robot.keypoints(q, kps.name, shrink=shrink + d * cfg.keypoint_shrink_std).numpy() for d in (-1, 1))
            summary["uncertainty"] = uncertainty(result, T_final, kp3d, det.uv, det.confidence, used, K, dist, cfg.bootstrap, shrink_points)
            if cfg.outline:

                def agreement(T: np.ndarray, among: np.ndarray = vis.keypoint_ok) -> float:
                    """Share of the detections `among (T, K)` (default: the selected ones) that `T`
                    reprojects within the RANSAC radius."""
                    return keypoint_agreement(T, kp3d, det.uv, among, K, dist, thr)

                from ctrnetx.pipeline.outline import distinct_configurations

                as_start = cfg.outline_starts and cfg.outline_frames_start
                photograph = cfg.outline_photo_frame_fit and len(distinct_configurations(episode.joints)) == 1
                T_frames_start = _frames_start(episode, robot, kps, kp3d, det, vis.keypoint_ok, K, dist, w, h, thr, cfg, px_scale) if as_start or photograph else None
                extra = []
                if as_start and T_frames_start is not None:
                    # a photograph's own fit already weighs its detections: judged by its edges alone
                    extra = [({"start": "single frames", "judged_by_edges": True} if photograph else {"start": "single frames"}, T_frames_start)]
                photo_fit = T_frames_start if photograph else None
                T_final = _outline_step(episode, robot, T_final, summary, cfg, agreement, used, px_scale, extra, photo_fit)
        else:
            summary["reason"] = result.reason
    else:
        candidates = _frame_candidates(robot, kps, kp3d, det, vis.keypoint_ok, K, dist, w, h, thr, cfg, reasons)
        chosen: list[int | None] = [0 if c else None for c in candidates]  # without the outline: the first
        T_frames = [c[0][1] if c else None for c in candidates]
        shares: list[float | None] = [None] * len(episode)
        if cfg.outline and any(candidates):
            from ctrnetx.pipeline.outline import align_frames

            chosen, T_frames, summary["frame_outline"], shares = align_frames(episode, robot, candidates, kp3d, det.uv, frame_outline_config(cfg, px_scale), progress)
        frame_sources = [None] * len(episode)
        for i, j in enumerate(chosen):
            if j is not None:
                frame_sources[i], _, used[i] = candidates[i][j]
            elif T_frames[i] is not None:  # no PnP pose: a neighbouring frame's pose fitted to this frame's outline
                from ctrnetx.pipeline.outline import TRACKED_LABEL

                frame_sources[i], reasons[i] = TRACKED_LABEL, None
        conf = [(float(det.confidence[i][used[i]].mean()) if used[i].any() else float("nan")) if T is not None else 0.0 for i, T in enumerate(T_frames)]
        # the frames the model's own cues trust set the consensus the third cue compares with
        trusted = [T is not None and frame_verdict(conf[i], shares[i], cfg)["label"] == "usable" for i, T in enumerate(T_frames)]
        consensus = consensus_distances(T_frames, kp3d, trusted)
        frame_verdicts = _chained_frame_verdicts(T_frames, conf, shares, consensus, _track_sources(summary.get("frame_outline", {}).get("track", {})), cfg)
        labels = [v["label"] for v in frame_verdicts if v is not None]
        summary["frame_verdicts"] = {"usable": labels.count("usable"), "doubtful": labels.count("doubtful"), "edge_share_measured": bool(cfg.outline), "consensus_measured": any(c is not None for c in consensus),
                                     "carried_from_frame_before": sum(bool(v and v.get("carried_from_frame_before")) for v in frame_verdicts)}
        posed = [T for T in T_frames if T is not None]
        usable = [T for T, v in zip(T_frames, frame_verdicts) if v is not None and v["label"] == "usable"]
        good = usable or posed  # the episode estimate: the usable frames' poses, else all
        summary["combined_from"] = "usable frames" if usable else "all frames with a pose"
        if good:
            T_final = combine_poses(good)
            t = np.stack([T[:3, 3] for T in good])
            summary["uncertainty"] = {"spread_translation_m": float(np.sqrt(np.trace(np.cov(t.T)))) if len(good) > 1 else float("nan")}
        else:
            summary["reason"] = "no frame had enough usable keypoints for PnP"
    # reprojection error of the used keypoints under the final estimate
    if T_final is not None and used.any():
        proj, _ = project_with_depth(T_final, K, kp3d, dist)
        err = np.linalg.norm(proj - det.uv, axis=-1)[used]
        summary["reprojection_error_px"] = {"mean": float(err.mean()), "median": float(np.median(err))}
    summary["frames_total"] = len(episode)
    summary["reprojection_threshold_px"] = thr  # RANSAC / re-selection radius: reprojection_threshold x the diagonal of the view the network saw
    summary["frames_used"] = int(used.any(1).sum())
    summary["keypoints_used"] = int(used.sum())
    if cfg.mode == "batch" and T_final is not None:
        unc, floor_t, floor_r = summary["uncertainty"], cfg.sigma_floor_translation_m, cfg.sigma_floor_rotation_deg
        if cfg.sigma_reference_pose is not None:
            moved = pose_errors(T_final, np.asarray(cfg.sigma_reference_pose, dtype=np.float64).reshape(4, 4))
            unc["moved_from_reference_m"], unc["moved_from_reference_deg"] = moved["translation_m"], moved["rotation_deg"]
            floor_t, floor_r = floor_t + moved["translation_m"], floor_r + moved["rotation_deg"]  # the move may continue the start's own error
        apply_sigma_floor(unc, floor_t, floor_r)
        if cfg.sigma_reference_pose is not None and unc.get("sigma_source") == "floor":
            unc["sigma_source"] = "moved"
        summary["verdict"] = verdict(summary, cfg)
    summary["settings"] = asdict(cfg)
    summary["keypoint_set"] = kps.name
    summary["keypoint_names"] = list(kps.names)
    single = cfg.mode == "single"
    return Calibration(T_final, summary, list(episode.image_names), det.uv, det.confidence, vis, used, T_frames if single else None, reasons if single else None, frame_verdicts, frame_sources if single else None)


def outline_pixel_scale(view_px: float, width: int, height: int) -> float | None:
    """The outline's pixel scale (`OutlineConfig.pixel_scale`) when the network saw a view with a
    diagonal of `view_px` smaller than the `width` x `height` image (crops of a small robot): its
    pixel settings follow that view. None: the image's own."""
    if view_px >= np.hypot(width, height):
        return None
    from ctrnetx.pipeline.outline import REFERENCE_WIDTH_PX

    return view_px / float(np.hypot(width, height)) * width / REFERENCE_WIDTH_PX


def keypoint_agreement(T: np.ndarray, kp3d: np.ndarray, uv: np.ndarray, selected: np.ndarray, K: np.ndarray, dist, radius_px: float) -> float:
    """Share of `selected (T, K)` detections `uv (T, K, 2)` px within `radius_px` of the projection
    of `kp3d (T, K, 3)` (base frame, m) under `T`; NaN when none is selected."""
    proj, z = project_with_depth(T, K, kp3d, dist)
    close = (np.linalg.norm(proj - uv, axis=-1) < radius_px) & (z > 0)
    return float(close[selected].mean()) if selected.any() else float("nan")


def _used_mask(selection: np.ndarray, inliers: np.ndarray) -> np.ndarray:
    """The keypoints a PnP rests on, shaped like its `selection`: its `inliers` (one per selected keypoint)."""
    used = np.zeros_like(selection, dtype=bool)
    used[selection] = inliers
    return used


def _frame_candidates(robot: Robot, kps, kp3d, det: Detections, selected, K, dist, w, h, thr, cfg: CalibrationConfig, reasons: list) -> list[list[tuple[str, np.ndarray, np.ndarray]]]:
    """Single mode: each frame's candidate poses `(label, T (4, 4), used (K,))`, from PnP on its
    selected keypoints ("all keypoints") and, with `cfg.frame_without_tool_part` and the outline on
    (which chooses), without the keypoints of the robot's tool part ("without PART"), when the
    first rests on any of them or gave no pose. Frames without a candidate get the first PnP's
    reason in `reasons`."""
    tool = robot.tool_part if (cfg.frame_without_tool_part and cfg.outline) else None
    tool_cols = np.array([p == tool for p in kps.parts]) if tool else np.zeros(len(kps.parts), bool)
    out = []
    for i in range(len(selected)):
        cands = []
        r, use = _solve_and_reselect(kp3d[i], det.uv[i], det.confidence[i], selected[i], K, dist, w, h, thr, cfg)
        if r.ok:
            cands.append(("all keypoints", r.T_cam_obj, _used_mask(use, r.inliers)))
        if tool_cols.any() and ((cands and (cands[0][2] & tool_cols).any()) or (not cands and (selected[i] & tool_cols).any())):
            conf = np.where(tool_cols, 0.0, det.confidence[i])  # so that re-selection cannot bring them back
            r2, use2 = _solve_and_reselect(kp3d[i], det.uv[i], conf, selected[i] & ~tool_cols, K, dist, w, h, thr, cfg)
            if r2.ok:
                cands.append((f"without {tool}", r2.T_cam_obj, _used_mask(use2, r2.inliers)))
        if not cands:
            reasons[i] = r.reason
        out.append(cands)
    return out


def frame_outline_config(cfg: CalibrationConfig, pixel_scale: float | None):
    """The `OutlineConfig` of single frames' fits (single mode, and the batch start from single
    frames) that `cfg` asks for."""
    from ctrnetx.pipeline.outline import OutlineConfig

    return OutlineConfig(ignore_tool=cfg.outline_ignore_tool, rerender_px=cfg.outline_rerender_px, pixel_scale=pixel_scale, fine_loss_scale_px=cfg.outline_fine_loss_scale_px,
                         frame_judge_within_px=cfg.outline_frame_judge_within_px or None, render_supersample=cfg.outline_supersample, frame_supersample_rounds=cfg.outline_frame_supersample_rounds,
                         frame_wide_starts_below=cfg.outline_frame_wide_starts_below, frame_wide_starts_min_gain=cfg.outline_frame_wide_starts_min_gain,
                         frame_track=cfg.outline_frame_track, frame_track_min_gain=cfg.outline_frame_track_min_gain,
                         frame_track_hold_share=cfg.outline_frame_track_hold_share, frame_track_jump_m=cfg.outline_frame_track_jump_m,
                         frame_track_alone_edge_share=cfg.outline_frame_track_alone_edge_share, frame_track_skip_within_px=cfg.outline_frame_track_skip_within_px,
                         frame_track_backward=cfg.outline_frame_track_backward)


def _frames_start(episode: Episode, robot: Robot, kps, kp3d: np.ndarray, det: Detections, selected: np.ndarray, K, dist, w: int, h: int, thr: float, cfg: CalibrationConfig, pixel_scale: float | None) -> np.ndarray | None:
    """A start for the episode alignment from single frames: single mode's pose (PnP, then fitted to
    the frame's outline and keypoints) of one frame per configuration the start choice uses,
    combined (`combine_poses`); None with fewer frame poses than 3, or than the episode's
    configurations where it has only one or two (a photograph's start is then the frame's own
    fit, the pose single mode would report)."""
    from types import SimpleNamespace

    from ctrnetx.pipeline.outline import align_frames, representative_frames

    ocfg = replace(frame_outline_config(cfg, pixel_scale), frame_wide_starts_below=0.0, frame_track=False)
    frames = representative_frames(episode.joints, ocfg.start_frames)
    sub = SimpleNamespace(uv=det.uv[frames], confidence=det.confidence[frames])
    reasons: list = [None] * len(frames)
    found = _frame_candidates(robot, kps, kp3d[frames], sub, selected[frames], K, dist, w, h, thr, cfg, reasons)
    candidates: list = [[] for _ in range(len(episode))]
    for i, c in zip(frames, found):
        candidates[i] = c
    need = min(3, len(frames))
    if sum(bool(c) for c in candidates) < need:
        return None
    _, poses, _, _ = align_frames(episode, robot, candidates, kp3d, det.uv, ocfg)
    posed = [T for T in poses if T is not None]
    return combine_poses(posed) if len(posed) >= need else None


def _outline_step(episode: Episode, robot: Robot, T_keypoints: np.ndarray, summary: dict, cfg: CalibrationConfig, agreement, used: np.ndarray, pixel_scale: float | None = None, extra_starts: list = (),
                  photo_fit: np.ndarray | None = None) -> np.ndarray:
    """Refine the keypoint estimate on the robot's outline (`pipeline.outline`); records what it did
    in `summary["outline"]` (with the keypoint estimate) and returns the pose to report.
    `agreement(T, among=selected)`: share of the detections `among` that pose `T` explains; with
    `cfg.outline_starts`, several starts are compared on the selected detections first. The
    alignment is dropped when its pose explains `cfg.outline_max_agreement_loss` fewer of the
    detections the keypoint estimate rests on (`used (T, K)`) than that estimate; the pose
    reported then is `photo_fit (4, 4)` where given (a photograph's own fit to both cues,
    `CalibrationConfig.outline_photo_frame_fit`), else the keypoint estimate.
    `pixel_scale`: `OutlineConfig.pixel_scale`."""
    from ctrnetx.pipeline.outline import OutlineConfig, align_outline

    ocfg = OutlineConfig(rounds=cfg.outline_rounds, ignore_tool=cfg.outline_ignore_tool, bootstrap=cfg.bootstrap, rerender_px=cfg.outline_rerender_px, start_rotations_deg=tuple(cfg.outline_start_rotations_deg), keep_within_px=cfg.outline_keep_within_px, pixel_scale=pixel_scale, render_supersample=cfg.outline_supersample, supersample_rounds=cfg.outline_supersample_rounds, fine_loss_scale_px=cfg.outline_fine_loss_scale_px, start_judge_within_px=cfg.outline_start_judge_within_px or None, trusted_edge_share=cfg.outline_trusted_edge_share, keypoint_start_from_brief=cfg.outline_keypoint_start_from_brief)
    T, record = align_outline(episode, robot, T_keypoints, ocfg, agreement if cfg.outline_starts else None, extra_starts)
    before, after = agreement(T_keypoints, used), agreement(T, used)
    record["keypoint_agreement_before"], record["keypoint_agreement_after"] = round(before, 4), round(after, 4)
    record["max_agreement_loss"] = cfg.outline_max_agreement_loss
    # an outline on edges almost everywhere, in several configurations, by a fit that its own
    # bootstrap pins down (a fit that slid far off onto texture does not: held-out syn_ep/1, 6 m)
    determined = record.get("sigma_translation_m", np.inf) <= cfg.verdict_doubtful_m and record.get("sigma_rotation_deg", np.inf) <= cfg.verdict_doubtful_deg
    trusted = determined and ocfg.trusts(record.get("edge_share_within_keep_px_after", 0.0), record.get("frames", 0))
    record["trusted_edge_share"] = ocfg.trusted_edge_share
    if record["kept"] and before - after > cfg.outline_max_agreement_loss and trusted:
        # the keypoints disagree, but an outline that lies almost entirely on edges in several
        # configurations is not a fit to clutter: the detections are what is wrong
        record["trusted_over_keypoints"] = True
    elif record["kept"] and before - after > cfg.outline_max_agreement_loss:
        # the outline found a pose the keypoints contradict (a wrong fit on a small or hidden
        # robot): the two cues disagree, the keypoint estimate is reported, or in a photograph
        # the frame's own fit, which weighs both
        record["kept"], record["contradicts_keypoints"], record["T_cam_base_outline"] = False, True, T.tolist()
        T = T_keypoints if photo_fit is None else photo_fit
        record["reported"] = "keypoint estimate" if photo_fit is None else "frame fit"
    dt = float(np.linalg.norm(T[:3, 3] - T_keypoints[:3, 3]))
    dr = _angle_deg(T[:3, :3], T_keypoints[:3, :3])
    summary["outline"] = {**record, "min_edge_share": ocfg.min_edge_share, "moved_translation_m": dt, "moved_rotation_deg": dr, "T_cam_base_keypoints": T_keypoints.tolist()}
    unc = summary["uncertainty"]
    if record["kept"] and "sigma_translation_m" in record:
        # the reported 1-sigma is the outline's; the keypoint estimate's stays next to it
        unc["keypoint_sigma_translation_m"], unc["keypoint_sigma_rotation_deg"] = unc["sigma_translation_m"], unc["sigma_rotation_deg"]
        unc["sigma_translation_m"], unc["sigma_rotation_deg"] = record["sigma_translation_m"], record["sigma_rotation_deg"]
        unc["sigma_source"] = "outline"
    return T


def used_keypoints(cal: Calibration, robot: Robot, keypoint_set: str, joints: np.ndarray, det: Detections) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The keypoints the estimate rests on: 3D in the base frame `(N, 3)`, detections `(N, 2)` px
    and confidences `(N,)`."""
    used = cal.used  # (T, K)
    kp3d = robot.keypoints(torch.as_tensor(joints, dtype=torch.float64), keypoint_set).numpy()
    return kp3d[used], det.uv[used], det.confidence[used]


def calibration_json(cal: Calibration, robot: Robot, model_path: str | None) -> dict:
    return {
        "T_cam_base": cal.T_cam_base.tolist() if cal.T_cam_base is not None else None,
        "robot": robot.name,
        "model": model_path or "built-in",
        **cal.summary,
        "frames": cal.frame_records(),
    }


def remove_earlier_results(out_dir: str) -> int:
    """Delete what an earlier calibration wrote into `out_dir` (calibration.json, overlay.mp4,
    overlays/NNNNN.png) so that no stale overlay sits next to new results; other files are left
    alone. Returns how many files were removed."""
    import glob
    import re

    paths = [os.path.join(out_dir, n) for n in ("calibration.json", "overlay.mp4")]
    paths += [p for p in glob.glob(os.path.join(out_dir, "overlays", "*.png")) if re.fullmatch(r"\d{5}\.png", os.path.basename(p))]
    removed = 0
    for p in paths:
        if os.path.exists(p):
            os.remove(p)
            removed += 1
    return removed


def calibrate_episode(episode_dir: str, out_dir: str, model_path: str | None = None, cfg: CalibrationConfig | None = None, overlays: int = 12, video: bool = True, progress: bool = True) -> dict:
    """Calibrate the episode in `episode_dir`; write `out_dir/calibration.json` and overlays.

    Raises `InputError` (after writing calibration.json with the reason) when no pose is found.
    """
    cfg = cfg or CalibrationConfig()
    if not os.path.isdir(episode_dir):
        raise InputError(f"episode folder not found: {episode_dir}")
    robot = load_robot(robot_ref_of(episode_dir))
    episode = load_episode(episode_dir, robot.joint_names)
    model = load_model(model_path, robot.name)
    cal = calibrate(episode, robot, model, cfg, progress)
    os.makedirs(out_dir, exist_ok=True)
    stale = remove_earlier_results(out_dir)
    result = calibration_json(cal, robot, model_path)
    if stale:
        result["replaced_earlier_files"] = stale
    write_json(os.path.join(out_dir, "calibration.json"), result)
    if cal.T_cam_base is None:
        raise InputError(f"no camera pose found: {cal.summary.get('reason')}; check that the robot is in view (wrote {os.path.join(out_dir, 'calibration.json')})")
    if overlays > 0 or video:
        from ctrnetx.pipeline.overlay import write_overlays

        result["overlays"] = write_overlays(episode, robot, cal, out_dir, count=overlays, video=video, progress=progress)
    return result
