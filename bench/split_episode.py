"""Split an episode in time into two episodes (first frames / the rest), e.g. to self-train on one
part of a real episode and score on joint configurations it did not see; or into N consecutive
windows, short episodes of a few configurations each from one camera (`--windows N --out DIR`:
DIR/episodes/w0 ... w{N-1}, frames split as evenly as whole numbers allow, the last takes the rest).

    python bench/split_episode.py EP --first A --rest B [--fraction 0.5]
    python bench/split_episode.py EP --windows 7 --out DIR

Both halves get the episode's camera.json, robot.json and, where present, ground_truth.json and
dataset_extrinsics.json (the camera is fixed, so one pose holds for both); images are linked, not
copied. Prints how many frames and distinct joint configurations each half holds.
"""

from __future__ import annotations

import argparse
import csv
import os
import shutil
import sys

from ctrnetx.data.episode import load_episode, robot_ref_of
from ctrnetx.pipeline.outline import distinct_configurations
from ctrnetx.robot.spec import load_robot

EPISODE_FILES = ("camera.json", "robot.json", "ground_truth.json", "dataset_extrinsics.json")


def write_part(src: str, out: str, header: list[str], rows: list[list[str]]) -> None:
    if os.path.exists(out):
        sys.exit(f"error: {out} exists; remove it or choose another folder")
    os.makedirs(os.path.join(out, "images"))
    for name in EPISODE_FILES:
        if os.path.exists(os.path.join(src, name)):
            shutil.copy(os.path.join(src, name), os.path.join(out, name))
    with open(os.path.join(out, "joints.csv"), "w", newline="") as f:
        w = csv.writer(f, lineterminator="\n")
        w.writerow(header)
        w.writerows(rows)
    for row in rows:
        os.symlink(os.path.abspath(os.path.join(src, "images", row[0])), os.path.join(out, "images", row[0]))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("episode")
    ap.add_argument("--first", help="folder for the first frames")
    ap.add_argument("--rest", help="folder for the other frames")
    ap.add_argument("--fraction", type=float, default=0.5, help="share of the frames in --first")
    ap.add_argument("--windows", type=int, default=0, help="instead: this many consecutive windows, into --out")
    ap.add_argument("--out", help="with --windows: the dataset folder to write")
    args = ap.parse_args()
    with open(os.path.join(args.episode, "joints.csv"), newline="") as f:
        table = list(csv.reader(f))
    header, rows = table[0], table[1:]
    if args.windows:
        if not args.out or not 1 < args.windows <= len(rows):
            sys.exit(f"error: --windows needs --out and 2 to {len(rows)} windows ({len(rows)} frames)")
        size = len(rows) // args.windows
        outs = [os.path.join(args.out, "episodes", f"w{k}") for k in range(args.windows)]
        for k, out in enumerate(outs):
            write_part(args.episode, out, header, rows[k * size : (k + 1) * size if k < args.windows - 1 else len(rows)])
    else:
        if not args.first or not args.rest:
            sys.exit("error: give --first and --rest (or --windows N --out DIR)")
        cut = int(round(args.fraction * len(rows)))
        if not 0 < cut < len(rows):
            sys.exit(f"error: --fraction {args.fraction} leaves one part empty ({len(rows)} frames)")
        write_part(args.episode, args.first, header, rows[:cut])
        write_part(args.episode, args.rest, header, rows[cut:])
        outs = [args.first, args.rest]
    robot = load_robot(robot_ref_of(args.episode))
    for out in outs:
        ep = load_episode(out, robot.joint_names)
        print(f"{out}: {len(ep)} frames, {len(distinct_configurations(ep.joints))} distinct joint configurations")


if __name__ == "__main__":
    main()
