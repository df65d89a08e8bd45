"""Self-training by geometrically checked pseudo-labels (`ctrnetx selftrain --method labels`).

An episode has one fixed camera and known joints, so the keypoints of all its frames must agree
with a single `T_cam_base`. Each round:

1. the teacher (the starting model, later the previous round's student) detects keypoints on
   every unlabelled frame and the episode is calibrated in batch mode (RANSAC + re-selection);
2. every keypoint gets a label from that pose (`label_episode`):
   - *detected*: a keypoint the pose rests on (a PnP inlier) whose detection lies within
     `label_radius` of its projection gets a target at its projection (weight 1): the pose pools
     all frames, so its projections are more precise than single detections (on shifted-domain
     validation episodes, 3.0 px median error against 5.2 px for the detections themselves);
     `label_at="detection"` keeps the detection instead; with `refine_rounds`, the pose is first
     refined against the teacher's masks (render and compare), which measured no better;
   - *rendered* (`render_weight`): a keypoint the teacher did not find near its projection, but
     that the robot rendered at the episode pose shows (its own link's surface at its pixel and
     depth), gets its projection as the target. This is where the teacher's bias is: on panda_1
     (v11's batch pose) such labels lie 1.8 px (median) from the reference projections while the
     detections of the same keypoints lie 10.9 px from them, 75.6 px in the close-ups;
   - *filled in* (`fill_weight`, off by default: worse on validation episodes): a keypoint the
     teacher did not find, whose projection lands in the frame and inside the teacher's robot
     mask, gets its projection as the target;
   - *out of frame*: a keypoint projected clearly outside the image is taught "no peak" (weight
     `out_of_frame_weight`), which is what partial views need;
   - every other keypoint gets no loss.
   Episodes whose calibration verdict is `doubtful`, whose pose rests on too few keypoints, whose
   keypoints disagree with it (median reprojection error above `max_episode_error`, or
   `max_outline_episode_error` when the pose was refined on the robot's outline and the
   outline lies on image edges) or where fewer than `min_labels_per_frame` detections per frame
   agree with it give no labels;
3. the student learns those labels on strongly augmented copies of the frames (the pre-training
   augmentations: geometry, colour, blur, noise, occluders), with the teacher's robot mask (or,
   with `mask_target="rendered"`, the robot's silhouette rendered at the episode pose) and part
   probabilities as soft targets, mixed with labelled synthetic frames of the pre-training
   domain (`source`; without them the model drifted on the measured domain shift, docs/adapting.md).

No ground truth is read and no checkpoint is chosen by a score: the run's result is its last
model. Report accuracy on other episodes than the ones trained on (the model's metadata lists them).

Run folder: `config.json`, `labels_<round>.npz` and `labels_<round>.json` (per-episode label
counts), `checkpoint.pt` (resume), `model.safetensors` (latest weights; with `blend_start`, after the last
round, their average with the starting model's, the self-trained ones in
`model_selftrained.safetensors`), `metrics.jsonl`.
"""

from __future__ import annotations

import json
import os
import time
from dataclasses import asdict, dataclass, field

import cv2
import numpy as np
import torch
from tqdm import tqdm

from ctrnetx.codecs.heatmap import HeatmapCodec
from ctrnetx.data.augment import AugmentConfig, augment_sample
from ctrnetx.data.episode import Episode, load_episode, robot_ref_of
from ctrnetx.data.frames import FrameDataset, list_frames, resize_uv
from ctrnetx.data.io import keep_jsonl_records, read_image, write_json
from ctrnetx.errors import InputError
from ctrnetx.models.keypoint_net import KeypointNet
from ctrnetx.models.store import average_states, load_model, save_model
from ctrnetx.geometry.intrinsics import in_image, project_with_depth, rescale_pixels
from ctrnetx.pipeline.calibrate import CalibrationConfig, calibrate_from_detections, run_detection, used_keypoints
from ctrnetx.pipeline.detect import Detections, network_input_size
from ctrnetx.pipeline.refine import refine_pose
from ctrnetx.robot.model import Robot
from ctrnetx.robot.spec import load_robot
from ctrnetx.train.keypoints import apply_gradients, collate_frames, keypoint_loss
from ctrnetx.train.run_folder import RunFolder


DEFAULT_SOURCE_SEED = 11  # of the synthetic frames rendered for `selftrain_episodes` when given none


class NoPseudoLabelsError(InputError):
    """No episode gave pseudo-labels: the starting model's keypoints agree with no pose."""


@dataclass
class PseudoLabelConfig:
    episodes: list[str]
    out: str
    init: str | None = None  # starting model; None = the built-in one
    rounds: int = 3  # chosen on validation episodes (2 and 4 were worse there)
    steps_per_round: int = 300
    batch_size: int = 8
    lr: float = 5e-5  # chosen on shifted-domain validation episodes (3e-4 was worse there)
    weight_decay: float = 1e-4
    label_radius: float = 0.02  # a detection is a label when within this fraction of the image diagonal of its projection
    label_at: str = "projection"  # where such a label sits: "projection" (at the episode's pose: the pose averages the detections' noise) or "detection"
    render_weight: float = 0.0  # weight of labels at the projection of keypoints the robot rendered at the episode pose shows, where the teacher missed them; 0 = none
    # frames are drawn for training with probability proportional to 1 + this x the share of
    # their labels that the teacher missed (`rendered` or `filled`): frames the model gets wrong
    # are seen more often; 0 = every labelled frame alike
    hard_frame_gain: float = 0.0
    # the model written at the end is this share of the starting model's weights plus the rest of
    # the self-trained model's (a weight average, `models.store.average_states`; the self-trained
    # one alone stays in `model_selftrained.safetensors`); 0 = the self-trained model itself
    blend_start: float = 0.0
    render_depth_tolerance_m: float = 0.02  # ... a keypoint shows when its link covers a pixel within 2 px of it at a depth this close to its own
    mask_target: str = "teacher"  # the robot-mask target: "teacher" (its predicted masks) or "rendered" (the robot's silhouette at the episode pose; the teacher's where the robot has no URDF to render)
    fill_weight: float = 0.0  # weight of labels at the projection of keypoints the teacher missed; 0 = none (0.3 was worse on validation episodes)
    out_of_frame_weight: float = 1.0  # weight of "no peak" for keypoints projected outside the image
    out_of_frame_margin: float = 0.03  # ... by more than this fraction of the diagonal
    max_episode_error: float = 0.02  # episodes whose median reprojection error exceeds this fraction of the diagonal give no labels
    # ... when the pose was refined on the robot's outline (`outline`), the labels rest on the
    # outline and the keypoints' disagreement with it is mostly the detector's bias, which is what
    # self-training is to remove: the limit is then this looser one, and the outline itself must
    # lie on image edges (`OutlineConfig.min_edge_share`). On panda_1 the outline pose is 2.0 px
    # (median) from the reference projections while the detections are 8.7 px from it.
    max_outline_episode_error: float = 0.04
    min_episode_keypoints: int = 20  # ... and those whose pose rests on fewer keypoints
    outline: bool = True  # label under the episode pose refined on the robot's outline (`pipeline.outline`)
    refine_rounds: int = 0  # in the first N rounds, each episode's pose is refined against the teacher's masks before labelling; ~30 s per episode, no better on validation episodes (docs/adapting.md)
    min_labels_per_frame: float = 4.0  # ... and those where fewer detections per frame agree with the pose (a wrong pose that fits a few keypoints)
    heatmap_weight: float = 100.0
    mask_weight: float = 0.5
    part_weight: float = 0.2
    source: list[str] = field(default_factory=list)  # labelled synthetic dataset folders mixed in (pre-training domain)
    source_fraction: float = 0.875  # share of each batch from `source` (validation episodes: 0 drifted; 0.5 < 0.75 < 0.875)
    seed: int = 0
    checkpoint_every: int = 50
    augment: AugmentConfig = field(default_factory=AugmentConfig)


@dataclass
class EpisodeLabels:
    """Pseudo-labels of one episode's frames: `uv (T, K, 2)` target px in the original images,
    `weight (T, K)` (0 = no loss), `in_frame (T, K)` (False: target "no peak"), `mask (T, h, w)` and
    `parts (T, P)` the teacher's probabilities; `counts` per label kind; `missed (T,)` the share
    of each frame's labels at keypoints the teacher missed (0 for a frame without labels)."""

    uv: np.ndarray
    weight: np.ndarray
    in_frame: np.ndarray
    mask: np.ndarray
    parts: np.ndarray
    counts: dict
    missed: np.ndarray | None = None


def label_episode(ep: Episode, robot: Robot, keypoint_set: str, part_names: list[str], det: Detections, cfg: PseudoLabelConfig, refine: bool = False) -> tuple[EpisodeLabels | None, dict]:
    """Pseudo-labels from the teacher's detections `det` and the batch pose they give (see the
    module doc); with `refine`, that pose is first refined against the teacher's masks and kept
    when the silhouettes agree better. Returns `(None, record)` when the episode gives no labels."""
    cal = calibrate_from_detections(ep, robot, keypoint_set, part_names, det, CalibrationConfig(bootstrap=0, reselect=True, outline=cfg.outline))
    record: dict = {"episode": ep.root}
    if cal.T_cam_base is None:
        return None, {**record, "skipped": cal.summary.get("reason", "no pose")}
    T_label = cal.T_cam_base
    if refine:
        T_ref, rec = refine_pose(robot, cal.T_cam_base, ep.joints, det.mask_prob, ep.intrinsics, keypoints=used_keypoints(cal, robot, keypoint_set, ep.joints, det))
        record["refine"] = rec
        if rec.get("frames") and rec["soft_iou_after"] > rec["soft_iou_before"]:
            T_label = T_ref
    intr = ep.intrinsics
    diag = float(np.hypot(intr.width, intr.height))
    used = cal.used
    err_med = cal.summary.get("reprojection_error_px", {}).get("median", np.inf)
    record.update(keypoints_used=int(used.sum()), reprojection_median_px=round(float(err_med), 3))
    if used.sum() < cfg.min_episode_keypoints:
        return None, {**record, "skipped": f"the pose rests on {int(used.sum())} keypoints, fewer than {cfg.min_episode_keypoints}"}
    outline = cal.summary.get("outline") or {}
    on_outline = bool(outline.get("kept"))
    record["pose"] = "outline" if on_outline else "keypoints"
    verdict = cal.summary.get("verdict", {})
    if verdict.get("label") == "doubtful":
        return None, {**record, "skipped": f"the calibration is doubtful: {'; '.join(verdict.get('reasons', []))}"}
    limit = cfg.max_outline_episode_error if on_outline else cfg.max_episode_error
    if err_med > limit * diag:
        return None, {**record, "skipped": f"median reprojection error {err_med:.1f} px, above {limit * diag:.1f} px ({100 * limit:g} % of the diagonal)"}
    kp3d = robot.keypoints(torch.as_tensor(ep.joints, dtype=torch.float64), keypoint_set).numpy()
    proj, z = project_with_depth(T_label, intr.K, kp3d, ep.distortion)
    dist = np.linalg.norm(proj - det.uv, axis=-1)
    m = cfg.out_of_frame_margin * diag
    inside = in_image(proj, intr.width, intr.height, z)
    detected = used & inside & (dist < cfg.label_radius * diag)
    far_out = (z > 0) & ((proj[..., 0] < -m) | (proj[..., 0] > intr.width + m) | (proj[..., 1] < -m) | (proj[..., 1] > intr.height + m))
    h, w = det.mask_prob.shape[1:]
    grown = grow_masks(det.mask_prob > 0.5)
    at_mask = np.round(rescale_pixels(np.nan_to_num(proj), w / intr.width, h / intr.height))
    mu = np.clip(at_mask[..., 0], 0, w - 1).astype(int)
    mv = np.clip(at_mask[..., 1], 0, h - 1).astype(int)
    frame = np.broadcast_to(np.arange(len(ep))[:, None], mu.shape)
    views = render_episode(robot, ep, T_label) if cfg.render_weight > 0 or cfg.mask_target == "rendered" else None
    rendered = ~detected & inside & rendered_visibility(robot, keypoint_set, views, proj, z, cfg.render_depth_tolerance_m) if cfg.render_weight > 0 and views is not None else np.zeros_like(detected)
    filled = ~detected & ~rendered & inside & (grown[frame, mv, mu] > 0) if cfg.fill_weight > 0 else np.zeros_like(detected)
    out = ~detected & far_out & (cfg.out_of_frame_weight > 0)
    proj_safe = np.nan_to_num(proj, nan=-1e4, posinf=-1e4, neginf=-1e4)
    uv = np.where(detected[..., None], det.uv, proj_safe) if cfg.label_at == "detection" else proj_safe
    weight = np.where(detected, 1.0, np.where(rendered, cfg.render_weight, np.where(filled, cfg.fill_weight, np.where(out, cfg.out_of_frame_weight, 0.0)))).astype(np.float32)
    if detected.sum() < cfg.min_labels_per_frame * len(ep):
        return None, {**record, "detected": int(detected.sum()), "skipped": "too few detections agree with the pose"}
    counts = {"detected": int(detected.sum()), "rendered": int(rendered.sum()), "filled": int(filled.sum()), "out_of_frame": int(out.sum()), "none": int((weight == 0).sum())}
    mask = rendered_silhouettes(views, h, w) if cfg.mask_target == "rendered" and views is not None else det.mask_prob
    record["mask_target"] = "rendered" if mask is not det.mask_prob else "teacher"
    labelled = ((detected | rendered | filled) & (weight > 0)).sum(1)
    missed = np.where(labelled > 0, ((rendered | filled) & (weight > 0)).sum(1) / np.maximum(labelled, 1), 0.0).astype(np.float32)
    labels = EpisodeLabels(uv.astype(np.float32), weight, ~out, mask.astype(np.float32), det.part_prob.astype(np.float32), counts, missed)
    return labels, {**record, **counts}


def render_episode(robot: Robot, ep: Episode, T_cam_base: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]] | None:
    """The robot rendered at `T_cam_base` (4, 4) with each frame's joints, at the episode's image
    size: per frame `(seg (H, W) int16, depth (H, W) m)` as in `render.synthetic` (seg >= 0: a link
    of the robot; depth inf off the robot), one render per distinct joint configuration (frames
    with the same joints share the arrays). The URDF's meshes only: a tool that is not in it does
    not show. None when the robot has no URDF file to render."""
    from ctrnetx.render.synthetic import RenderSettings, SyntheticRenderer

    if robot.urdf.source_path is None:
        return None
    renderer = SyntheticRenderer(robot, robot.urdf.source_path, RenderSettings(max_faces_per_mesh=2000), num_props=0)
    views: dict[bytes, tuple[np.ndarray, np.ndarray]] = {}
    frames = []
    try:
        for t in range(len(ep)):
            key = np.asarray(ep.joints[t], dtype=np.float64).tobytes()
            if key not in views:
                renderer.set_joints(ep.joints[t])
                view = renderer.render(ep.intrinsics, T_cam_base, rgb=False)
                views[key] = (view.seg, view.depth)
            frames.append(views[key])
    finally:
        renderer.close()
    return frames


def rendered_visibility(robot: Robot, keypoint_set: str, views: list[tuple[np.ndarray, np.ndarray]], proj: np.ndarray, z: np.ndarray, depth_tolerance_m: float, window_px: int = 2) -> np.ndarray:
    """`(T, K)` bool: keypoint k of frame t shows in the rendered robot `views` (`render_episode`):
    a pixel of its own link within `window_px` of its projection `proj (T, K, 2)` px has a rendered
    depth within `depth_tolerance_m` of the keypoint's `z (T, K)` m."""
    shows = np.zeros(z.shape, dtype=bool)
    link = np.array([robot.link_index(name) for name in robot.keypoint_set(keypoint_set).links])
    for t, (seg, depth) in enumerate(views):
        for k in np.nonzero(in_image(proj[t], seg.shape[1], seg.shape[0], z[t]))[0]:
            u, v = int(round(proj[t, k, 0])), int(round(proj[t, k, 1]))
            win = (slice(max(0, v - window_px), v + window_px + 1), slice(max(0, u - window_px), u + window_px + 1))
            shows[t, k] = bool(np.any((seg[win] == link[k]) & (np.abs(depth[win] - z[t, k]) < depth_tolerance_m)))
    return shows


def rendered_silhouettes(views: list[tuple[np.ndarray, np.ndarray]], height: int, width: int) -> np.ndarray:
    """`(T, height, width)` float32 in [0, 1]: the share of each pixel the rendered robot `views`
    (`render_episode`) cover, at the teacher's mask resolution (area resampling)."""
    cache: dict[int, np.ndarray] = {}
    out = np.empty((len(views), height, width), dtype=np.float32)
    for t, (seg, _) in enumerate(views):
        if id(seg) not in cache:
            cache[id(seg)] = cv2.resize((seg >= 0).astype(np.float32), (width, height), interpolation=cv2.INTER_AREA)
        out[t] = cache[id(seg)]
    return out


def grow_masks(masks: np.ndarray, size: int = 5) -> np.ndarray:
    """Boolean masks `(T, h, w)` dilated by a `size` x `size` square, frame by frame (OpenCV takes at
    most 128 channels, so an episode's frames cannot go as channels of one image)."""
    kernel = np.ones((size, size), np.uint8)
    return np.stack([cv2.dilate(m.astype(np.uint8), kernel) > 0 for m in masks]) if len(masks) else np.zeros_like(masks, dtype=bool)


class PseudoLabelDataset(torch.utils.data.Dataset):
    """Pseudo-labelled frames as training samples, in `FrameDataset`'s item format (`uv` at the
    network input, `weight`, `in_frame`, `visible`, soft `mask` and `parts`)."""

    def __init__(self, episodes: list[Episode], labels: list[EpisodeLabels], input_size: tuple[int, int], augment: AugmentConfig | None, seed: int = 0):
        self.width, self.height = input_size
        self.augment = augment
        self.seed = seed
        self.epoch = 0
        self.items = [(ep, lab, i) for ep, lab in zip(episodes, labels) for i in range(len(ep)) if lab.weight[i].any()]
        self._images: dict[str, np.ndarray] = {}

    def draw_probabilities(self, hard_frame_gain: float) -> np.ndarray | None:
        """`(len(self),)` probabilities of drawing each item: proportional to 1 + `hard_frame_gain`
        x the share of its frame's labels at keypoints the teacher missed; None (uniform) when the
        gain is 0 or the labels do not say."""
        if hard_frame_gain <= 0 or any(lab.missed is None for _, lab, _ in self.items):
            return None
        w = np.array([1.0 + hard_frame_gain * float(lab.missed[i]) for _, lab, i in self.items])
        return w / w.sum()

    def __len__(self) -> int:
        return len(self.items)

    def _image(self, ep: Episode, i: int) -> np.ndarray:
        path = ep.image_path(i)
        if path not in self._images:  # episodes are small; keep the resized frames
            self._images[path] = cv2.resize(read_image(path), (self.width, self.height), interpolation=cv2.INTER_AREA)
        return self._images[path]

    def __getitem__(self, k: int) -> dict:
        ep, lab, i = self.items[k]
        intr = ep.intrinsics
        sx, sy = self.width / intr.width, self.height / intr.height
        rgb = self._image(ep, i)
        mask = cv2.resize(lab.mask[i], (self.width, self.height), interpolation=cv2.INTER_LINEAR)
        uv = resize_uv(lab.uv[i].astype(np.float64), sx, sy)
        if self.augment is not None:
            rng = np.random.default_rng([self.seed, self.epoch, k, 7])
            rgb, mask, uv = augment_sample(rng, rgb, mask, uv, self.augment)
        inside = in_image(uv, self.width, self.height)
        in_frame = lab.in_frame[i] & inside
        weight = lab.weight[i].copy()
        moved_out = lab.in_frame[i] & ~inside  # the augmentation pushed a labelled point out: "no peak" is then right
        weight[moved_out & (weight > 0)] = 1.0
        return {
            "image": torch.from_numpy(np.ascontiguousarray(rgb)).permute(2, 0, 1).float() / 255.0,
            "uv": torch.from_numpy(uv).float(),
            "in_frame": torch.from_numpy(in_frame),
            "visible": torch.from_numpy(in_frame & (weight > 0)),
            "weight": torch.from_numpy(weight).float(),
            "mask": torch.from_numpy(np.clip(mask, 0, 1).astype(np.float32))[None],
            "parts": torch.from_numpy(lab.parts[i].copy()),
            "scale": torch.tensor([sx, sy], dtype=torch.float32),
        }


def _save_labels(path: str, labels: list[EpisodeLabels | None]) -> None:
    arrays = {}
    for j, lab in enumerate(labels):
        if lab is not None:
            for f in ("uv", "weight", "in_frame", "mask", "parts", "missed"):
                if getattr(lab, f) is not None:
                    arrays[f"{j}_{f}"] = getattr(lab, f)
    tmp = path + ".tmp.npz"
    np.savez_compressed(tmp, **arrays)
    os.replace(tmp, path)


def _load_labels(path: str, n: int) -> list[EpisodeLabels | None]:
    with np.load(path) as z:  # label files written before `missed` existed load without it
        return [EpisodeLabels(*(z[f"{j}_{f}"] for f in ("uv", "weight", "in_frame", "mask", "parts")), {}, z[f"{j}_missed"] if f"{j}_missed" in z else None) if f"{j}_uv" in z else None for j in range(n)]


def _random_batch(dataset, n: int, rng: np.random.Generator, p: np.ndarray | None = None) -> dict:
    """`n` random items of `dataset` as one batch, drawn with probabilities `p` (None: uniform)."""
    return collate_frames([dataset[int(i)] for i in rng.choice(len(dataset), size=n, replace=len(dataset) < n, p=p)])


def _config_dict(cfg: PseudoLabelConfig) -> dict:
    d = json.loads(json.dumps(asdict(cfg)))
    d["episodes"] = [os.path.abspath(p) for p in cfg.episodes]
    return d


def selftrain_labels(cfg: PseudoLabelConfig, episodes: list[Episode], progress: bool = True) -> dict:
    """Run (or resume) self-training by pseudo-labels; returns a summary."""
    if not episodes:
        raise InputError("no episodes to self-train on")
    if not 0.0 <= cfg.source_fraction < 1.0:
        raise InputError(f"source fraction must be in [0, 1), got {cfg.source_fraction}: some of every batch must be the episodes' frames")
    if cfg.label_at not in ("projection", "detection"):
        raise InputError(f"unknown label position '{cfg.label_at}': use projection or detection")
    if cfg.mask_target not in ("teacher", "rendered"):
        raise InputError(f"unknown mask target '{cfg.mask_target}': use teacher or rendered")
    if not 0.0 <= cfg.blend_start < 1.0:
        raise InputError(f"the starting model's share of the final weights (blend start) must be in [0, 1), got {cfg.blend_start}")
    torch.manual_seed(cfg.seed)
    model = load_model(cfg.init)
    robot = load_robot(model.cfg.robot)
    for ep in episodes:
        if ep.robot_ref != model.cfg.robot:
            raise InputError(f"episode {ep.root} is of robot '{ep.robot_ref}', the model is for '{model.cfg.robot}'")
    ks, parts = model.cfg.keypoint_set, list(model.cfg.part_names)
    run = RunFolder(cfg.out)
    mine = _config_dict(cfg)
    run.claim(mine, may_change=("rounds", "steps_per_round", "blend_start"), what="self-training run", defaults=_config_dict(PseudoLabelConfig(cfg.episodes, cfg.out)))
    size = network_input_size(model, episodes[0].intrinsics.width, episodes[0].intrinsics.height)
    source = None
    if cfg.source and cfg.source_fraction > 0:
        # resized to the episodes' network input (synthesise them at the camera's aspect ratio: `ctrnetx synth --size`)
        source = FrameDataset(list_frames(cfg.source), ks, parts, size, cfg.augment, cfg.seed)
        if len(source) == 0:
            raise InputError(f"no labelled frames in {cfg.source}; make some with `ctrnetx synth`")
    opt = torch.optim.AdamW(model.parameters(), lr=cfg.lr, weight_decay=cfg.weight_decay)
    rnd, step = 0, 0
    ck = run.load()
    if ck is not None:
        model.load_state_dict(ck["model"])
        opt.load_state_dict(ck["optimizer"])
        rnd, step = int(ck["round"]), int(ck["step"])
    codec = HeatmapCodec(model.cfg.stride, model.cfg.sigma_px)
    metrics_path = run.metrics_path
    keep_jsonl_records(metrics_path, lambda r: (r["round"], r["step"]) <= (rnd, step))  # steps after the checkpoint are redone
    meta = {"selftrain_episodes": mine["episodes"], "init": cfg.init or "built-in", "method": "labels"}
    n_src = min(cfg.batch_size - 1, int(round(cfg.batch_size * cfg.source_fraction))) if source is not None else 0
    t0 = time.time()
    summary_rounds = []
    while rnd < cfg.rounds:
        labels_path = os.path.join(cfg.out, f"labels_{rnd}.npz")
        if os.path.exists(labels_path):
            labels = _load_labels(labels_path, len(episodes))
        else:
            model.eval()
            labels, records = [], []
            for ep in tqdm(episodes, desc=f"round {rnd + 1}: pseudo-labels", unit="episode", disable=None if progress else True):
                det = run_detection(model, ep, CalibrationConfig(), progress=False)
                lab, rec = label_episode(ep, robot, ks, parts, det, cfg, refine=rnd < cfg.refine_rounds)
                labels.append(lab)
                records.append(rec)
            _save_labels(labels_path, labels)
            write_json(os.path.join(cfg.out, f"labels_{rnd}.json"), records)
        kept = [(ep, lab) for ep, lab in zip(episodes, labels) if lab is not None]
        if not kept:
            records_path = os.path.join(cfg.out, f"labels_{rnd}.json")
            with open(records_path) as f:
                skipped = [r for r in json.load(f) if "skipped" in r]
            example = f" (for example {skipped[0]['episode']}: {skipped[0]['skipped']})" if skipped else ""
            raise NoPseudoLabelsError(f"no episode gave pseudo-labels{example}: the starting model's keypoints do not agree well enough with one pose; self-train on episodes where more of the robot is in view, or allow a larger error with --max-episode-error (details: {records_path})")
        target = PseudoLabelDataset([e for e, _ in kept], [lab for _, lab in kept], size, cfg.augment, cfg.seed + rnd)
        draw = target.draw_probabilities(cfg.hard_frame_gain)
        model.train()
        bar = tqdm(total=cfg.steps_per_round, initial=step, desc=f"round {rnd + 1}/{cfg.rounds}: train", unit="step", disable=None if progress else True)
        while step < cfg.steps_per_round:
            rng = np.random.default_rng([cfg.seed, rnd, step])
            target.epoch = step
            batch = _random_batch(target, cfg.batch_size - n_src, rng, draw)
            if n_src:
                source.epoch = rnd * cfg.steps_per_round + step
                b2 = _random_batch(source, n_src, rng)
                batch = {k: torch.cat([batch[k], b2[k]]) for k in ("image", "uv", "in_frame", "weight", "mask", "parts")}
            out = model(batch["image"].contiguous(memory_format=torch.channels_last))
            loss, parts_loss = keypoint_loss(out, batch, codec, cfg)  # soft mask and part targets (`EpisodeLabels.mask`, `.parts`)
            apply_gradients(model, opt, loss)
            step += 1
            bar.update(1)
            bar.set_postfix(loss=f"{loss.item():.4f}")
            if step % 10 == 0:
                with open(metrics_path, "a") as f:
                    f.write(json.dumps({"round": rnd, "step": step, "loss": loss.item(), **parts_loss, "elapsed_s": round(time.time() - t0, 1)}) + "\n")
            done = step == cfg.steps_per_round
            if step % cfg.checkpoint_every == 0 or done:
                r_next, s_next = (rnd + 1, 0) if done else (rnd, step)
                run.save({"model": model.state_dict(), "optimizer": opt.state_dict(), "round": r_next, "step": s_next})
                save_model(model, os.path.join(cfg.out, "model.safetensors"), {**meta, "round": r_next, "step": s_next})
        bar.close()
        summary_rounds.append({"round": rnd, "episodes_labelled": len(kept), "frames": len(target)})
        rnd, step = rnd + 1, 0
    final = os.path.join(cfg.out, "model.safetensors")
    if cfg.blend_start > 0:
        final = blend_with_start(model, cfg.init, cfg.blend_start, cfg.out, {**meta, "round": rnd, "step": 0})
    elif os.path.exists(os.path.join(cfg.out, "model_selftrained.safetensors")):
        save_model(model, final, {**meta, "round": rnd, "step": 0})  # an earlier blend of this run is undone
    return {"rounds": summary_rounds, "episodes": len(episodes), "model": final}


def blend_with_start(model: KeypointNet, init: str | None, share: float, out: str, metadata: dict) -> str:
    """Write the self-trained `model` to OUT/model_selftrained.safetensors and, to
    OUT/model.safetensors, the weight average of `share` of the starting model `init` (None: the
    built-in one) and `1 - share` of it; returns the latter's path. Repeating it (a resumed run
    that had finished) writes the same files."""
    save_model(model, os.path.join(out, "model_selftrained.safetensors"), metadata)
    blended = load_model(init, model.cfg.robot)
    blended.load_state_dict(average_states([blended.state_dict(), model.state_dict()], [share, 1.0 - share]))
    path = os.path.join(out, "model.safetensors")
    save_model(blended, path, {**metadata, "blend_start": share})
    return path


def render_source(folder: str, frames: int, robot_ref: str, width: int, height: int, progress: bool = True) -> str:
    """Render (once; resumable) `frames` labelled synthetic full views at `width` x `height` into
    `folder`, to mix into self-training; returns `folder`."""
    from ctrnetx.data.synth_writer import SynthJob, config_from_options, generate

    generate(SynthJob(folder, frames, DEFAULT_SOURCE_SEED, robot_ref, 2), config_from_options("full", width, height, 30), progress=progress, leave_bar=False)
    return folder


def selftrain_episodes(episode_dirs: list[str], out: str, init: str | None = None, source: list[str] | None = None, source_frames: int = 1500, note=print, progress: bool = True, **overrides) -> dict:
    """`selftrain_labels` on episode folders of one robot, into the run folder `out`. Without
    `source` (and with `source_fraction > 0`), `source_frames` labelled synthetic frames at the
    episodes' image size are rendered into OUT/source first. `note` receives one-line messages;
    `overrides`: PseudoLabelConfig fields. Returns selftrain_labels' summary."""
    if not episode_dirs:
        raise InputError("no episodes to self-train on")
    robots = {robot_ref_of(p) for p in episode_dirs}
    if len(robots) > 1:
        raise InputError(f"the episodes are of several robots ({', '.join(sorted(robots))}); self-train on one robot's episodes")
    robot_ref = robots.pop()
    robot = load_robot(robot_ref)
    episodes = [load_episode(p, robot.joint_names) for p in episode_dirs]
    cfg = PseudoLabelConfig(episodes=list(episode_dirs), out=out, init=init, **overrides)
    cfg.source = list(source or [])
    if not cfg.source and cfg.source_fraction > 0:
        w, h = episodes[0].intrinsics.width, episodes[0].intrinsics.height
        folder = os.path.join(out, "source")
        note(f"rendering {source_frames} labelled synthetic frames at {w}x{h} into {folder} (once; 1,500 take about a minute on 2 cores), mixed into every batch so that the model does not forget")
        cfg.source = [render_source(folder, source_frames, robot_ref, w, h, progress)]
    elif not cfg.source:
        note("note: no synthetic frames mixed in (--source-fraction 0); without them self-training drifted on the measured domain shift (docs/adapting.md)")
    return selftrain_labels(cfg, episodes, progress)
