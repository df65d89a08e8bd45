"""Episodes per minute of `calibrate-all` on this machine: the local engine and a local Ray with
1 and 2 workers (one CPU thread per episode on Ray; the local engine uses all threads), on
synthetic episodes made here, and whether the engines give the same poses.

    python bench/calibrate_all_speed.py [--episodes 8] [--frames 40] [--workers 1 2]

Each run starts from an empty output folder; Ray's start-up (a few seconds) is counted, so short
runs understate what a long run reaches.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import tempfile
import time

import numpy as np

from ctrnetx.data.synth_writer import SynthJob, config_from_options, generate
from ctrnetx.pipeline.calibrate import CalibrationConfig
from ctrnetx.pipeline.many import calibrate_all


def poses(out: str) -> dict[str, np.ndarray]:
    found = {}
    for folder, _, files in os.walk(out):
        if "calibration.json" in files:
            with open(os.path.join(folder, "calibration.json")) as f:
                T = json.load(f)["T_cam_base"]
            if T is not None:
                found[os.path.relpath(folder, out)] = np.asarray(T)
    return found


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--episodes", type=int, default=8)
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2])
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        data = os.path.join(tmp, "data")
        cfg = dataclasses.replace(config_from_options("episode", 320, 240, args.frames), p_episode_partial=0.5)
        generate(SynthJob(data, args.episodes, 8001, "panda", 2), cfg, progress=False)
        runs = [("local", None, None), ("local, 1 thread", None, 1)] + [(f"ray, {w} worker(s)", w, 1) for w in args.workers]
        results = {}
        print(f"{args.episodes} episodes x {args.frames} frames, 320x240, {os.cpu_count()} CPUs")
        for name, workers, threads in runs:
            out = os.path.join(tmp, name.replace(" ", "_").replace(",", ""))
            t0 = time.perf_counter()
            r = calibrate_all(data, out, CalibrationConfig(), progress=False, engine="ray" if workers else "local", workers=workers, threads=threads)
            seconds = time.perf_counter() - t0
            results[name] = poses(out)
            print(f"{name:22s} {seconds:6.1f} s  {60 * r['episodes'] / seconds:5.1f} episodes/min  ({r['calibrated']} with a pose)")
        ref = results["local, 1 thread"]
        for name, found in results.items():
            if name.startswith("ray"):
                diff = max((np.abs(found[k] - ref[k]).max() for k in ref if k in found), default=float("nan"))
                print(f"largest difference of T_cam_base, {name} vs local with 1 thread: {diff:.2e}")


if __name__ == "__main__":
    main()
