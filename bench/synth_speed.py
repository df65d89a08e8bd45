"""Synthetic data throughput: images per second at 320x240 and 640x480 with 1 and 2 workers.

    python bench/synth_speed.py [--num 200]

Writes into a temporary folder (deleted afterwards); labels are produced exactly as in
`ctrnetx synth`. The first run of a robot builds its decimated-mesh cache, so one warm-up
dataset is generated first.
"""

import argparse
import shutil
import tempfile
import time

from ctrnetx.data.synth_writer import SynthJob, config_from_options, generate


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--num", type=int, default=200)
    ap.add_argument("--regime", default="full")
    args = ap.parse_args()
    tmp = tempfile.mkdtemp(prefix="ctrnetx-bench-")
    try:
        generate(SynthJob(f"{tmp}/warm", 8, workers=1), config_from_options(args.regime, 160, 120, 5), progress=False)
        print(f"{'size':>9} {'workers':>7} {'images':>6} {'seconds':>8} {'img/s':>7}")
        for (w, h) in [(320, 240), (640, 480)]:
            for workers in (1, 2):
                out = f"{tmp}/{w}x{h}_{workers}"
                t0 = time.perf_counter()
                generate(SynthJob(out, args.num, seed=1, workers=workers), config_from_options(args.regime, w, h, 5), progress=False)
                dt = time.perf_counter() - t0
                print(f"{w}x{h:<5} {workers:>7} {args.num:>6} {dt:>8.1f} {args.num / dt:>7.1f}")
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
