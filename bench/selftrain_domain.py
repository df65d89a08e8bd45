"""Self-training across a domain shift: accuracy on held-out episodes of a new domain before and
after `ctrnetx selftrain` on other, unlabelled episodes of that domain.

    ctrnetx synth shift_train --regime episode --num 10 --frames 24 --seed 3001 --settings bench/domains/shifted.yaml
    ctrnetx synth shift_test  --regime episode --num 8  --frames 24 --seed 3002 --settings bench/domains/shifted.yaml
    python bench/selftrain_domain.py --train shift_train --test shift_test --run runs/selftrain --steps 200

The starting model is the built-in one (or --init); its training data used the default
randomisation. Self-training never reads ground truth; the test episodes (other seeds) are only
used for the numbers printed here, and the script refuses test episodes the run trained on.
"""

import argparse
import json
import os
import time

import torch

from ctrnetx.models.store import model_metadata
from ctrnetx.pipeline.evaluate import evaluate, find_episodes
from ctrnetx.train.selftrain import SelfTrainConfig, selftrain


def _row(name: str, m: dict) -> str:
    s = m["modes"]["batch"]
    return f"{name:>22} {s['auc_add'] * 100:>7.1f} {s['mean_add_m'] * 1000:>10.1f} {s['median_add_m'] * 1000:>12.1f} {s['success_rate'] * 100:>8.0f}%"


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--train", required=True)
    ap.add_argument("--test", required=True)
    ap.add_argument("--val", default=None, help="episodes scored too, for choosing settings (report --test)")
    ap.add_argument("--run", required=True)
    ap.add_argument("--init", default=None)
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--lr", type=float, default=5e-5)
    ap.add_argument("--pseudo-label-weight", type=float, default=0.0, help="> 0: pseudo-labels at refined poses, heads held to the start")
    ap.add_argument("--heads-only", action="store_true", help="freeze the backbone")
    ap.add_argument("--episode-masks", action="store_true", help="self-train against the training episodes' own masks/ (an upper bound: masks as good as a segmentation tool's)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    train_eps, test_eps = find_episodes(args.train), find_episodes(args.test)
    val_eps = find_episodes(args.val) if args.val else []
    overlap = {os.path.abspath(p) for p in train_eps} & {os.path.abspath(p) for p in test_eps + val_eps}
    if overlap:
        raise SystemExit(f"test / validation episodes overlap the training episodes: {sorted(overlap)[:3]}")
    t0 = time.time()
    w = args.pseudo_label_weight
    r = selftrain(SelfTrainConfig(episodes=train_eps, out=args.run, init=args.init, steps=args.steps, lr=args.lr, refine_first=w > 0, pseudo_label_weight=w, anchor_weight=1.0 if w > 0 else 0.0, train_backbone=not args.heads_only, mask_source="episode" if args.episode_masks else "model"))
    train_s = time.time() - t0
    trained_on = set(model_metadata(r["model"])["selftrain_episodes"])
    assert not trained_on & {os.path.abspath(p) for p in test_eps}
    before = evaluate(args.test, os.path.join(args.run, "eval_before"), ["batch"], args.init, progress=False)
    after = evaluate(args.test, os.path.join(args.run, "eval_after"), ["batch"], r["model"], progress=False)
    if args.val:
        val_before = evaluate(args.val, os.path.join(args.run, "val_before"), ["batch"], args.init, progress=False)
        val_after = evaluate(args.val, os.path.join(args.run, "val_after"), ["batch"], r["model"], progress=False)
    with open(os.path.join(args.run, "metrics.jsonl")) as f:
        steps = [json.loads(line) for line in f]
    used = [s for s in steps if not s.get("skipped")]
    first, last = used[: max(1, len(used) // 10)], used[-max(1, len(used) // 10):]
    iou = lambda rows: sum(s["soft_iou"] for s in rows) / len(rows)  # noqa: E731
    print(f"self-training: {r['steps']} steps on {r['episodes_used']} episodes ({r['episodes_skipped']} without a first estimate), {train_s:.0f} s")
    print(f"  silhouette soft IoU on training steps: first 10% {iou(first):.3f}, last 10% {iou(last):.3f}")
    print(f"held-out episodes of the new domain: {len(test_eps)} ({after['modes']['batch']['frames']} frames), batch mode, ADD on DREAM keypoints")
    print(f"{'model':>22} {'AUC':>7} {'mean ADD mm':>10} {'median ADD mm':>12} {'success':>9}")
    print(_row("before (starting model)", before))
    print(_row("after self-training", after))
    if args.val:
        print(f"validation episodes: {len(val_eps)}")
        print(_row("before (starting model)", val_before))
        print(_row("after self-training", val_after))


if __name__ == "__main__":
    main()
