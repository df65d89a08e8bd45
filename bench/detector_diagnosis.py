"""Where the keypoint detector's error comes from: fit (training against held-out frames), gross
against fine errors, per part and keypoint, against the robot's size in the image, against what
covers the point, the labels themselves, the heatmap codec's own floor, and on a real episode
with a reference pose, bias against spread and the error against the robot's height in the frame.

    python bench/detector_diagnosis.py --heldout D [--heldout D ...] [--train D ...] [--episode EP --cache C] [--model M] [--frames 300]

`--heldout` / `--train`: synthetic frame datasets (`ctrnetx synth DIR --regime full|partial`);
`--train` should hold frames the model was trained on (the same seed and settings as one of its
training sets: the model card lists them). `--episode`: episodes with `ground_truth.json` (e.g.
`ctrnetx convert realdev/panda_1 --format ctrnetx-panda --out EP`); their reference pose is taken
as truth. Errors are in pixels of the stored images (320x240 for the datasets above). A keypoint
counts when its label is visible (in the frame and not hidden: the generator's depth test); a
detection is "gross" when it lies more than 20 px from its label, "fine" otherwise. Nothing here
is a test: the tables are for reading.
"""

from __future__ import annotations

import argparse
import json
import os
import sys

import numpy as np
import torch

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))

from _bench_common import cached_detections, dataset_robot, episode_name, frame_labels, reference_projections  # noqa: E402

from ctrnetx.codecs.heatmap import HeatmapCodec  # noqa: E402
from ctrnetx.data.episode import find_episodes, load_episode, robot_ref_of  # noqa: E402
from ctrnetx.data.frames import list_frames  # noqa: E402
from ctrnetx.data.io import read_image, read_mask  # noqa: E402
from ctrnetx.data.relabel import derive_keypoint_labels  # noqa: E402
from ctrnetx.eval.episode_eval import load_ground_truth  # noqa: E402
from ctrnetx.models.store import load_model  # noqa: E402
from ctrnetx.pipeline.calibrate import CalibrationConfig  # noqa: E402
from ctrnetx.pipeline.detect import detect, network_input_size  # noqa: E402
from ctrnetx.robot.spec import load_robot  # noqa: E402

GROSS_PX = 20.0
# frame groups by the robot's height as a share of the image height (the held-out frames'
# 80-240 px bins of a 240 px image; training views span about 35-90 % of the image)
HEIGHT_SHARE_BINS = ((0.0, 0.33), (0.33, 0.5), (0.5, 0.67), (0.67, 0.83), (0.83, 1.0), (1.0, 1e3))
WINDOW_PX = 4  # half-size of the window whose pixels say what covers a point (9 x 9 px)
BATCH = 16


def frame_records(model, folders: list[str], frames: int, min_confidence: float, scales: tuple[float, ...] = (1.0,)) -> dict:
    """Detections against labels on up to `frames` synthetic frames of `folders`.

    Returns arrays over (frame, keypoint): `err` px, `visible`, `hidden` (in frame, labelled
    hidden), `confident`, `own_share` (share of the 9x9 px window around the label that its own
    link covers), `back_facing` and `unseen` (the label check, `data.relabel`: the surface faces
    away / its link covers no pixel within 2 px), `codec_err` px (the label encoded as the
    training target and decoded again), `confidence` (the heatmap's peak); per frame
    `robot_height` px (the robot's mask box)."""
    cfg = model.cfg
    codec = HeatmapCodec(cfg.stride, cfg.sigma_px)
    files = [f for f in list_frames(folders) if not f.endswith("ground_truth.json")][:frames]
    robots: dict[str, object] = {}
    rec: dict[str, list] = {k: [] for k in ("err", "visible", "hidden", "confident", "own_share", "back_facing", "unseen", "codec_err", "robot_height", "offset", "confidence")}
    for start in range(0, len(files), BATCH):
        chunk = files[start: start + BATCH]
        images, metas, segs = [], [], []
        for f in chunk:
            with open(f) as fh:
                metas.append(json.load(fh))
            stem = f[: -len(".json")]
            images.append(read_image(stem + ".jpg"))
            segs.append(read_mask(stem + "_seg.png"))
        det = detect(model, images, scales=scales)
        h, w = images[0].shape[:2]
        size = network_input_size(model, w, h)
        sx, sy = size[0] / w, size[1] / h
        for j, (f, meta, seg) in enumerate(zip(chunk, metas, segs)):
            robot = dataset_robot(f, robots)
            kps = robot.keypoint_set(cfg.keypoint_set)
            uv, in_frame, occluded = frame_labels(robot, meta, seg, cfg.keypoint_set)
            derived = derive_keypoint_labels(robot, meta, seg, cfg.keypoint_set)
            visible = in_frame & ~occluded
            diff = det.uv[j] - uv
            rec["offset"].append(diff)
            rec["err"].append(np.linalg.norm(diff, axis=1))
            rec["visible"].append(visible)
            rec["hidden"].append(in_frame & occluded)
            rec["confident"].append(det.confidence[j] >= min_confidence)
            rec["confidence"].append(det.confidence[j])
            own = np.full(len(uv), np.nan)
            unseen = np.zeros(len(uv), bool)
            for k in np.nonzero(in_frame)[0]:
                u, v = int(round(uv[k, 0])), int(round(uv[k, 1]))
                win = seg[max(0, v - WINDOW_PX): v + WINDOW_PX + 1, max(0, u - WINDOW_PX): u + WINDOW_PX + 1]
                own[k] = float(np.mean(win == 1 + robot.link_index(kps.links[k])))
                near = seg[max(0, v - 2): v + 3, max(0, u - 2): u + 3]
                unseen[k] = not np.any(near == 1 + robot.link_index(kps.links[k]))
            rec["own_share"].append(own)
            rec["unseen"].append(unseen)
            rec["back_facing"].append(np.asarray(derived["occluded"], bool) & ~unseen)
            uv_in = torch.from_numpy(np.nan_to_num(uv * np.array([sx, sy]), nan=-1e4))[None]
            hm = codec.encode(uv_in, torch.from_numpy(in_frame)[None], codec.heatmap_size(*size))
            back, _ = codec.decode(hm, "dark")
            rec["codec_err"].append(np.linalg.norm(back[0].numpy() / np.array([sx, sy]) - uv, axis=1))
            rows = np.nonzero(np.any((seg > 0) & (seg < 255), axis=1))[0]
            rec["robot_height"].append(float(rows[-1] - rows[0] + 1) if len(rows) else 0.0)
        print(f"  {start + len(chunk)} / {len(files)} frames", file=sys.stderr, end="\r")
    print(file=sys.stderr)
    out = {k: np.array(v) for k, v in rec.items()}
    out["names"] = list(robot.keypoint_set(cfg.keypoint_set).names)
    out["parts"] = list(robot.keypoint_set(cfg.keypoint_set).parts)
    return out


def summary(err: np.ndarray) -> dict:
    """median, p90, PCK@3/5, gross share and the median of the fine errors of a 1-D error array."""
    if len(err) == 0:
        return {"n": 0}
    fine = err[err <= GROSS_PX]
    return {"n": len(err), "median": float(np.median(err)), "p90": float(np.percentile(err, 90)), "pck3": float((err < 3).mean()),
            "pck5": float((err < 5).mean()), "gross": float((err > GROSS_PX).mean()), "fine_median": float(np.median(fine)) if len(fine) else float("nan")}


def row(label: str, s: dict, extra: str = "") -> str:
    if s.get("n", 0) == 0:
        return f"| {label} | 0 | - | - | - | - | - | - |{extra}"
    return (f"| {label} | {s['n']} | {s['median']:.2f} | {s['p90']:.1f} | {s['pck3']:.2f} | {s['pck5']:.2f} | {s['gross']:.0%} | {s['fine_median']:.2f} |{extra}")


HEAD = "| {} | keypoints | median px | p90 px | PCK@3 | PCK@5 | gross (> 20 px) | fine median px |{}\n|---|---|---|---|---|---|---|---|{}"


def keypoint_bias(offsets: np.ndarray) -> tuple[float, float]:
    """One keypoint's detections minus labels `(N, 2)` px -> |median offset| (bias) and the
    median distance around it (spread)."""
    b = np.median(offsets, 0)
    return float(np.linalg.norm(b)), float(np.median(np.linalg.norm(offsets - b, axis=1)))


def bias_spread(offset: np.ndarray, ok: np.ndarray) -> tuple[float, float]:
    """Median over keypoints of `keypoint_bias` of `offset (N, K, 2)` where `ok (N, K)`;
    keypoints with fewer than 5 detections are left out."""
    pairs = [keypoint_bias(offset[ok[:, k], k]) for k in range(offset.shape[1]) if ok[:, k].sum() >= 5]
    if not pairs:
        return float("nan"), float("nan")
    return float(np.median([p[0] for p in pairs])), float(np.median([p[1] for p in pairs]))


CONFIDENCE_BINS = ((0.1, 0.3), (0.3, 0.5), (0.5, 0.7), (0.7, 1.01))


def print_by_confidence(label: str, err: np.ndarray, conf: np.ndarray, groups: dict[str, np.ndarray]) -> None:
    """One row per confidence bin and group (boolean masks over `err`)."""
    print(HEAD.format(label, "", ""))
    for gname, g in groups.items():
        for lo, hi in CONFIDENCE_BINS:
            m = g & (conf >= lo) & (conf < hi)
            print(row(f"{gname}, confidence {lo:.1f}-{min(hi, 1):.1f}", summary(err[m])))


def print_frames(name: str, r: dict) -> None:
    vis = r["visible"]
    print(f"\n### {name}: by the detection's confidence, visible and hidden labels\n")
    print_by_confidence("labels", r["err"], r["confidence"], {"visible": vis, "hidden": r["hidden"]})
    print(f"\n### {name}: by part (visible labels)\n")
    print(HEAD.format("part", "", ""))
    parts = np.array(r["parts"])
    for part in dict.fromkeys(r["parts"]):
        m = vis & (parts == part)[None, :]
        print(row(part, summary(r["err"][m])))
    print(f"\n### {name}: by keypoint (visible labels)\n")
    print(HEAD.format("keypoint", " bias px | spread px |", "---|---|"))
    for k, kname in enumerate(r["names"]):
        m = vis[:, k]
        d = r["offset"][m, k]
        fine = d[np.linalg.norm(d, axis=1) <= GROSS_PX]
        b, spread = keypoint_bias(fine) if len(fine) else (float("nan"), float("nan"))
        print(row(kname, summary(r["err"][m, k]), f" {b:.2f} | {spread:.2f} |"))
    print(f"\n### {name}: by the robot's height in the image (mask box)\n")
    print(HEAD.format("robot height px", " frames |", "---|"))
    edges = [0, 80, 120, 160, 200, 240, 10_000]
    for lo, hi in zip(edges[:-1], edges[1:]):
        fm = (r["robot_height"] >= lo) & (r["robot_height"] < hi)
        print(row(f"{lo}-{hi if hi < 10_000 else ''}", summary(r["err"][vis & fm[:, None]]), f" {int(fm.sum())} |"))
    print(f"\n### {name}: by the share of the 9x9 px window around the point that its own link covers\n")
    print(HEAD.format("own-link share", "", ""))
    for lo, hi in ((0, 0.25), (0.25, 0.5), (0.5, 0.75), (0.75, 1.01)):
        m = vis & (r["own_share"] >= lo) & (r["own_share"] < hi)
        print(row(f"{lo:.2f}-{min(hi, 1):.2f}", summary(r["err"][m])))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--heldout", action="append", default=[], help="synthetic frame dataset the model never saw (repeatable)")
    ap.add_argument("--train", action="append", default=[], help="synthetic frame dataset the model was trained on (repeatable)")
    ap.add_argument("--episode", action="append", default=[], help="episode folder(s) with ground_truth.json (repeatable)")
    ap.add_argument("--cache", default=None, help="folder for cached detections of --episode")
    ap.add_argument("--model", default=None)
    ap.add_argument("--frames", type=int, default=300, help="frames per group of datasets")
    ap.add_argument("--scales", default="1", help="comma-separated network input scales whose heatmaps are fused (`CalibrationConfig.detect_scales`)")
    args = ap.parse_args()
    if not args.heldout and not args.episode:
        ap.error("give --heldout and/or --episode")
    torch.set_num_threads(2)
    model = load_model(args.model)
    thr = CalibrationConfig().confidence_threshold
    scales = tuple(float(x) for x in args.scales.split(","))
    groups = [("held-out frames", args.heldout)] + ([("training frames", args.train)] if args.train else [])
    recs = {}
    for name, folders in groups:
        if folders:
            print(f"{name}: {', '.join(folders)}", file=sys.stderr)
            recs[name] = frame_records(model, folders, args.frames, thr, scales)

    if recs:
        print("## Fit: training against held-out frames (visible labels, every detection)\n")
        print(HEAD.format("frames", " confident, median px | bias / spread px |", "---|---|"))
        for name, r in recs.items():
            vis = r["visible"]
            conf = vis & r["confident"]
            fine = vis & (r["err"] <= GROSS_PX)
            b, s = bias_spread(r["offset"], fine)
            print(row(f"{name} ({len(vis)})", summary(r["err"][vis]), f" {np.median(r['err'][conf]):.2f} | {b:.2f} / {s:.2f} |"))
        print("\n(bias: per keypoint, the median offset of its fine detections; spread: their median distance around it; medians over keypoints)")
        for name, r in recs.items():
            print(f"\n## Labels and codec, {name}\n")
            infr = r["visible"] | r["hidden"]
            vis = r["visible"]
            print(f"- in-frame keypoints {int(infr.sum())}, labelled visible {int(vis.sum())} ({vis.sum() / max(1, infr.sum()):.0%})")
            doubtful = vis & (r["unseen"] | r["back_facing"])
            print(f"- visible labels whose own link covers no pixel within 2 px: {r['unseen'][vis].mean():.1%}; "
                  f"whose surface faces away from the camera: {r['back_facing'][vis].mean():.1%}"
                  + (f"; their median error {np.median(r['err'][doubtful]):.2f} px" if doubtful.any() else ""))
            hid = r["hidden"]
            hc = hid & r["confident"]
            print(f"- hidden in-frame keypoints detected with confidence >= {thr:g} (they enter PnP): {hc.sum()} of {hid.sum()} "
                  f"({hc.sum() / max(1, hid.sum()):.0%}), median {np.median(r['err'][hc]) if hc.any() else float('nan'):.2f} px from the hidden point")
            print(f"- codec floor (label -> target heatmap -> DARK): median {np.median(r['codec_err'][infr]):.3f} px, p99 {np.percentile(r['codec_err'][infr], 99):.3f} px, "
                  f"max {np.max(r['codec_err'][infr]):.3f} px (labels at the image's edge, where the Gaussian is cut)")
        print_frames("held-out frames", recs["held-out frames"]) if "held-out frames" in recs else None

    if args.episode:
        print("\n## Real or reference-pose episodes (confident detections whose reference projection is in the frame)\n")
        print(HEAD.format("episode", " bias / spread px | keypoints with bias > 4 px |", "---|---|"))
        cfg = CalibrationConfig(detect_scales=scales)
        per_kp_rows = []
        by_conf, by_size = {}, {}
        for path in [p for d in args.episode for p in find_episodes(d)]:
            robot = load_robot(robot_ref_of(path))
            ep = load_episode(path, robot.joint_names)
            T_true = np.asarray(load_ground_truth(path)["T_cam_base"])
            det, _ = cached_detections(model, args.model, ep, path, cfg, args.cache)
            kps = robot.keypoint_set(model.cfg.keypoint_set)
            ref, inside = reference_projections(robot, kps, ep, T_true)
            ok = inside & (det.confidence >= thr)
            off = det.uv - ref
            err = np.linalg.norm(off, axis=-1)
            b, s = bias_spread(off, ok)
            n_bias = 0
            for k, kname in enumerate(kps.names):
                m = ok[:, k]
                if m.sum() >= 5:
                    bk, sk = keypoint_bias(off[m, k])
                    n_bias += int(bk > 4)
                    per_kp_rows.append((episode_name(path), kname, kps.parts[k], int(m.sum()), float(np.median(err[m, k])), bk, sk))
            print(row(episode_name(path), summary(err[ok]), f" {b:.2f} / {s:.2f} | {n_bias} |"))
            by_conf[episode_name(path)] = (err, det.confidence, inside)
            by_size[episode_name(path)] = (err, ok, (ref[..., 1].max(1) - ref[..., 1].min(1)) / ep.intrinsics.height)
        for name, (err, conf, inside) in by_conf.items():
            print(f"\n{name}, by the detection's confidence (reference projection in the frame):\n")
            print_by_confidence("detections", err, conf, {"in frame": inside})
        for name, (err, ok, height) in by_size.items():
            print(f"\n{name}, by the robot's height in the image (the box of its keypoints' reference projections, share of the image height; confident detections in the frame):\n")
            print(HEAD.format("robot height", " frames |", "---|"))
            for lo, hi in HEIGHT_SHARE_BINS:
                fm = (height >= lo) & (height < hi)
                print(row(f"{lo:.2f}-{hi:.2f}" if hi < 100 else f"over {lo:.2f} (cut by the frame)", summary(err[ok & fm[:, None]]), f" {int(fm.sum())} |"))
        print("\n| episode | keypoint | part | detections | median px | bias px | spread px |\n|---|---|---|---|---|---|---|")
        for e, kname, part, n, med, bn, sk in per_kp_rows:
            print(f"| {e} | {kname} | {part} | {n} | {med:.1f} | {bn:.1f} | {sk:.1f} |")


if __name__ == "__main__":
    main()
