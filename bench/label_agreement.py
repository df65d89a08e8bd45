"""How well keypoint visibility labels derived without depth (`ctrnetx.data.relabel`) agree with
the generator's depth test, for the keypoint set the frames were generated with.

    python bench/label_agreement.py DIR [--frames 300] [--set ctrnetx]

Prints, per back-facing threshold (the cosine between a surface point's normal and the viewing
ray above which it counts as hidden; "off" = segmentation only), the share of in-frame keypoints
whose derived label equals the depth test's, and the two kinds of disagreement.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

from ctrnetx.data.frames import list_frames
from ctrnetx.data.io import read_mask
from ctrnetx.data.relabel import derive_keypoint_labels
from ctrnetx.robot.spec import load_robot


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("data")
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--set", default="ctrnetx", help="a keypoint set stored with the frames (depth-tested)")
    ap.add_argument("--robot", default="panda")
    args = ap.parse_args()
    robot = load_robot(args.robot)
    files = list_frames([args.data])[: args.frames]
    settings = {"off": 2.0, "0.0": 0.0, "0.2": 0.2, "0.4": 0.4}
    counts = {k: np.zeros(3, dtype=int) for k in settings}  # agree, visible-but-hidden, hidden-but-visible
    total = 0
    for f in files:
        with open(f) as fh:
            meta = json.load(fh)
        seg = read_mask(f[: -len(".json")] + "_seg.png")
        kp = meta["keypoints"][args.set]
        inside = np.asarray(kp["in_frame"])
        truth = inside & ~np.asarray(kp["occluded"])
        total += int(inside.sum())
        for name, cos in settings.items():
            got = derive_keypoint_labels(robot, meta, seg, args.set, back_facing_cos=cos)
            vis = inside & ~np.asarray(got["occluded"])
            counts[name] += [int((vis == truth)[inside].sum()), int((vis & ~truth).sum()), int((truth & ~vis).sum())]
    print(f"{len(files)} frames, {total} in-frame keypoints of set '{args.set}'")
    print("| back-facing threshold | agree with depth test | labelled visible, depth says hidden | labelled hidden, depth says visible |")
    print("|---|---|---|---|")
    for name, (a, fp, fn) in counts.items():
        print(f"| {name} | {100 * a / max(total, 1):.1f} % | {fp} | {fn} |")


if __name__ == "__main__":
    main()
