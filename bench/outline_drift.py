"""How far the outline alignment walks away from the reference pose: the precision floor of the
outline evidence itself (renders, meshes, edge localisation), without the keypoint detector.

    python bench/outline_drift.py DIR [DIR ...] [--supersample 1 2] [--mesh-faces 2000] [--rounds 6] [--search-px 4] [--set NAME=VALUE ...]

For every episode with `ground_truth.json` under DIR, the batch outline alignment starts from the
reference pose, with a search radius that shrinks from `--search-px` to the default final one
over `--rounds` rounds, and the ADD (DREAM's 7 link origins, mm) between its result and the
reference pose is printed, once per `--supersample` factor (`OutlineConfig.render_supersample`, in
every round). `--set` changes any other `OutlineConfig` field (a number), e.g. `--set min_edge=2
--set image_blur_px=1.5`, to see what a setting does to the evidence's own precision.
With perfect renders and edges the drift would be 0; on real footage it also holds the
reference pose's own error and the URDF meshes against the real robot.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import time

import numpy as np
import torch

from ctrnetx.data.episode import find_episodes, load_episode, robot_ref_of
from ctrnetx.eval.episode_eval import load_ground_truth
from ctrnetx.eval.metrics import add_error
from ctrnetx.pipeline.outline import OutlineAligner, OutlineConfig, episode_frames, representative_frames, working_view
from ctrnetx.robot.spec import load_robot


def drift(path: str, cfg: OutlineConfig, rounds: int, search_px: float) -> tuple[float, float, float]:
    """ADD (mm) of the alignment started at the reference pose, its share of outline samples on
    edges at the end, and its seconds."""
    robot = load_robot(robot_ref_of(path))
    ep = load_episode(path, robot.joint_names)
    T_true = np.asarray(load_ground_truth(path)["T_cam_base"])
    frames = representative_frames(ep.joints, cfg.max_frames)
    intr, cfg = working_view(ep.intrinsics, cfg)
    size = None if intr is ep.intrinsics else (intr.width, intr.height)
    images = episode_frames(ep, frames, size)
    aligner = OutlineAligner(robot, cfg)
    t0 = time.perf_counter()
    try:
        T, record = aligner.align(T_true, ep.joints[frames], images, intr, rounds=rounds, uncertainty=False, search_start_px=search_px, require_gain=False)
    finally:
        aligner.close()
    dream = robot.keypoints(torch.as_tensor(ep.joints[frames], dtype=torch.float64), "dream").numpy()
    return 1000 * float(np.mean([add_error(T, T_true, p) for p in dream])), float(record["edge_share_after"]), time.perf_counter() - t0


def outline_changes(items: list[str]) -> dict:
    """`NAME=VALUE` strings as `OutlineConfig` field changes (numbers, typed like the default)."""
    fields = {f.name: f for f in dataclasses.fields(OutlineConfig)}
    out = {}
    for item in items:
        name, sep, value = item.partition("=")
        default = getattr(OutlineConfig(), name, None) if name in fields else None
        if not sep or not isinstance(default, (int, float)) or isinstance(default, bool):
            raise SystemExit(f"error: --set {item!r}: give NAME=VALUE for a numeric OutlineConfig field")
        try:
            out[name] = type(default)(value) if isinstance(default, int) else float(value)
        except ValueError:
            raise SystemExit(f"error: --set {item!r}: {value!r} is not a number") from None
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("dirs", nargs="+")
    ap.add_argument("--supersample", type=int, nargs="+", default=[1, 2])
    ap.add_argument("--mesh-faces", type=int, default=OutlineConfig.mesh_faces)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--search-px", type=float, default=4.0)
    ap.add_argument("--set", action="append", default=[], metavar="NAME=VALUE", help="another OutlineConfig field (a number)")
    args = ap.parse_args()
    changes = outline_changes(args.set)
    torch.set_num_threads(2)
    paths = [p for d in args.dirs for p in find_episodes(d) if os.path.exists(os.path.join(p, "ground_truth.json"))]
    if not paths:
        raise SystemExit("no episode with ground_truth.json under the given folders")
    head = " | ".join(f"x{s}: drift mm / on edges / s" for s in args.supersample)
    print(f"| episode | {head} |\n|---|" + "---|" * len(args.supersample))
    table = {s: [] for s in args.supersample}
    for p in paths:
        cells = []
        for s in args.supersample:
            cfg = dataclasses.replace(OutlineConfig(mesh_faces=args.mesh_faces, render_supersample=s, supersample_rounds=args.rounds), **changes)
            d, share, sec = drift(p, cfg, args.rounds, args.search_px)
            table[s].append(d)
            cells.append(f"{d:.1f} / {share:.2f} / {sec:.1f}")
        name = os.sep.join(os.path.normpath(p).split(os.sep)[-3:])
        print(f"| {name} | " + " | ".join(cells) + " |", flush=True)
    print("| **median** | " + " | ".join(f"**{np.median(table[s]):.1f}**" for s in args.supersample) + " |")


if __name__ == "__main__":
    main()
