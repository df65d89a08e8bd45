"""Does the network's output hold better evidence than its decoded keypoints? Two cheap
alternatives to one network pass with DARK, scored against the projections under an episode's
reference pose: another peak of the same heatmap, and the median of the keypoints decoded from
inputs shifted by part of a heatmap cell.

    python bench/heatmap_alternatives.py EPISODE... [--model M] [--min-confidence 0.3] [--shift-px 2.5]

Per episode, over keypoints whose reference projection lies in the frame and whose first-pass
confidence is at least --min-confidence (self-occlusion is not modelled):
- `peaks`: the heatmap's local maxima (5x5 cells, value > 0.05), the three highest, placed at
  their cell centres. Shares: the highest within 8 px, any of the three within 8 px, and of the
  keypoints whose highest peak is more than 15 px off, the share with another peak within 8 px.
  When that last share is small, a solver that chooses among several peaks per keypoint has
  nothing to choose from.
- `shifts`: the image translated by (0, 0), (s, 0), (0, s) and (s, s) px (s = --shift-px,
  border replicated), detected, shifted back; the median per coordinate over the four against
  the unshifted pass: median error and shares under 3 and 5 px. Ground truth is read only to score.
"""

from __future__ import annotations

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from _bench_common import episode_parser, reference_projections
from ctrnetx.data.episode import find_episodes, load_episode, robot_ref_of
from ctrnetx.data.io import read_image
from ctrnetx.eval.episode_eval import load_ground_truth
from ctrnetx.models.inference import inference_model
from ctrnetx.models.store import load_model
from ctrnetx.pipeline.detect import detect, network_input_size, prepare
from ctrnetx.robot.spec import load_robot

BATCH = 16


def heatmap_peaks(model, images: list[np.ndarray], top: int = 3) -> tuple[np.ndarray, np.ndarray]:
    """The `top` highest local maxima of each keypoint's heatmap: positions `(B, K, top, 2)` image
    px at cell centres (nan where fewer) and values `(B, K, top)`."""
    h, w = images[0].shape[:2]
    size = network_input_size(model, w, h)
    with torch.no_grad():
        hm = inference_model(model)(prepare(images, size)).heatmaps.float()
    is_peak = (hm == F.max_pool2d(hm, 5, 1, 2)) & (hm > 0.05)
    B, K, hh, ww = hm.shape
    uv = np.full((B, K, top, 2), np.nan)
    val = np.zeros((B, K, top))
    stride = model.cfg.stride
    for b in range(B):
        for k in range(K):
            ys, xs = torch.nonzero(is_peak[b, k], as_tuple=True)
            if len(ys) == 0:
                continue
            v = hm[b, k, ys, xs]
            order = torch.argsort(v, descending=True)[:top]
            n = len(order)
            uv[b, k, :n, 0] = ((xs[order].numpy() + 0.5) * stride - 0.5 + 0.5) * w / size[0] - 0.5
            uv[b, k, :n, 1] = ((ys[order].numpy() + 0.5) * stride - 0.5 + 0.5) * h / size[1] - 0.5
            val[b, k, :n] = v[order].numpy()
    return uv, val


def shifted_median(model, images: list[np.ndarray], shift_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Keypoints `(B, K, 2)` of the unshifted pass and the median over the four shifted passes."""
    passes = []
    for dx, dy in ((0.0, 0.0), (shift_px, 0.0), (0.0, shift_px), (shift_px, shift_px)):
        M = np.float32([[1, 0, dx], [0, 1, dy]])
        moved = [cv2.warpAffine(im, M, (im.shape[1], im.shape[0]), flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE) for im in images]
        passes.append(detect(model, moved).uv - np.array([dx, dy]))
    return passes[0], np.median(np.stack(passes), 0)


def main() -> None:
    ap = episode_parser(__doc__)
    ap.add_argument("--min-confidence", type=float, default=0.3)
    ap.add_argument("--shift-px", type=float, default=2.5)
    a = ap.parse_args()
    model = load_model(a.model)
    print("| episode | keypoints | highest peak: median px / within 8 px | any of 3 within 8 px | highest > 15 px off: another within 8 px | one pass: median / < 3 px / < 5 px | median of 4 shifted: median / < 3 px / < 5 px |")
    print("|---|---|---|---|---|---|---|")
    for path in [p for d in a.dirs for p in find_episodes(d)]:
        robot = load_robot(robot_ref_of(path))
        ep = load_episode(path, robot.joint_names)
        T_ref = np.asarray(load_ground_truth(path)["T_cam_base"])
        kps = robot.keypoint_set(model.cfg.keypoint_set)
        ref, inside = reference_projections(robot, kps, ep, T_ref)
        d_top, d_any, e_one, e_med = [], [], [], []
        for i0 in range(0, len(ep), BATCH):
            frames = list(range(i0, min(len(ep), i0 + BATCH)))
            images = [read_image(ep.image_path(i)) for i in frames]
            peaks, values = heatmap_peaks(model, images)
            one, med = shifted_median(model, images, a.shift_px)
            for j, i in enumerate(frames):
                ok = inside[i] & (values[j, :, 0] >= a.min_confidence)
                dist = np.linalg.norm(peaks[j] - ref[i][:, None, :], axis=-1)  # (K, 3), nan where no peak
                d_top.append(dist[ok, 0])
                d_any.append(np.nanmin(dist[ok], axis=1))
                e_one.append(np.linalg.norm(one[j] - ref[i], axis=-1)[ok])
                e_med.append(np.linalg.norm(med[j] - ref[i], axis=-1)[ok])
        top, best, one_e, med_e = (np.concatenate(x) for x in (d_top, d_any, e_one, e_med))
        if len(top) == 0:
            print(f"| {path} | 0 | - | - | - | - | - |")
            continue
        far = top > 15
        rescued = float(((best < 8) & far).sum() / far.sum()) if far.any() else float("nan")
        print(f"| {path} | {len(top)} | {np.median(top):.1f} / {np.mean(top < 8):.2f} | {np.mean(best < 8):.2f} | {rescued:.2f} of {int(far.sum())} |"
              f" {np.median(one_e):.2f} / {np.mean(one_e < 3):.2f} / {np.mean(one_e < 5):.2f} | {np.median(med_e):.2f} / {np.mean(med_e < 3):.2f} / {np.mean(med_e < 5):.2f} |", flush=True)


if __name__ == "__main__":
    main()
