"""Self-training across a domain shift: accuracy on held-out episodes of a new domain before and
after `ctrnetx selftrain` on other, unlabelled episodes of that domain.

    ctrnetx synth shift_train --regime episode --num 30 --frames 24 --seed 3004 --settings bench/domains/shifted.yaml
    ctrnetx synth shift_test  --regime episode --num 8  --frames 24 --seed 3002 --settings bench/domains/shifted.yaml
    python bench/selftrain_domain.py --train shift_train --test shift_test --run runs/selftrain --method labels

`--method labels` (pseudo-labels checked by each episode's pose, `train.pseudo_labels`) or
`silhouette` (differentiable PnP and silhouette loss, `train.selftrain`). The starting model is the
built-in one (or --init); its training data used the default randomisation. Self-training never
reads ground truth; the test episodes (other seeds) are only used for the numbers printed here,
and the script refuses test episodes the run trained on. `--baseline DIR` keeps the starting
model's scores there, so that several runs score it once.
"""

import argparse
import json
import os
import time

import torch

from ctrnetx.data.episode import load_episode, robot_ref_of
from ctrnetx.models.store import model_metadata
from ctrnetx.data.episode import find_episodes
from ctrnetx.pipeline.evaluate import evaluate
from ctrnetx.robot.spec import load_robot
from ctrnetx.train.pseudo_labels import PseudoLabelConfig, selftrain_labels
from ctrnetx.train.selftrain import SelfTrainConfig, selftrain


def _row(name: str, m: dict) -> str:
    s = m["modes"]["batch"]
    return f"{name:>24} {s['auc_add'] * 100:>7.1f} {s['mean_add_m'] * 1000:>10.1f} {s['median_add_m'] * 1000:>12.1f} {s['success_rate'] * 100:>8.0f}%"


def _scores(data: str, out: str, model: str | None, cache: str | None) -> dict:
    """`evaluate` in batch mode, read back from the cache when there (keyed by the folder's full
    path and the model file's contents, so two folders of one name or two models never share an entry)."""
    import hashlib

    from ctrnetx.models.store import default_model_path

    with open(model or default_model_path(), "rb") as f:
        weights = hashlib.sha256(f.read()).hexdigest()
    key = hashlib.sha256(f"{os.path.abspath(data)}|{weights}".encode()).hexdigest()[:12]
    path = os.path.join(cache, f"{os.path.basename(os.path.abspath(data))}_{key}.json") if cache else None
    if path and os.path.exists(path):
        with open(path) as f:
            return json.load(f)
    m = evaluate(data, out, ["batch"], model, progress=False)
    if path:
        os.makedirs(cache, exist_ok=True)
        with open(path, "w") as f:
            json.dump(m, f)
    return m


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--train", required=True)
    ap.add_argument("--test", required=True)
    ap.add_argument("--val", default=None, help="episodes scored too, for choosing settings (report --test)")
    ap.add_argument("--run", required=True)
    ap.add_argument("--init", default=None)
    ap.add_argument("--baseline", default=None, help="folder that caches the starting model's scores")
    ap.add_argument("--method", choices=("labels", "silhouette"), default="labels")
    ap.add_argument("--steps", type=int, default=300, help="optimiser steps (per round with --method labels)")
    ap.add_argument("--lr", type=float, default=None)
    ap.add_argument("--rounds", type=int, default=3, help="labels: label-and-train rounds")
    ap.add_argument("--source", action="append", default=[], help="labels: labelled synthetic folders mixed in")
    ap.add_argument("--source-fraction", type=float, default=0.875, help="labels: share of each batch from --source")
    ap.add_argument("--fill-weight", type=float, default=0.0, help="labels: weight of labels for keypoints the teacher missed")
    ap.add_argument("--refine-rounds", type=int, default=0, help="labels: first rounds whose poses are refined against the masks before labelling")
    ap.add_argument("--label-at", choices=("projection", "detection"), default="projection", help="labels: where a checked keypoint's label sits")
    ap.add_argument("--out-of-frame-weight", type=float, default=1.0, help="labels: weight of 'no peak' outside the image")
    ap.add_argument("--pseudo-label-weight", type=float, default=0.0, help="silhouette: > 0 adds pseudo-labels at refined poses, heads held to the start")
    ap.add_argument("--heads-only", action="store_true", help="silhouette: freeze the backbone")
    ap.add_argument("--episode-masks", action="store_true", help="silhouette: match the training episodes' own masks/ (an upper bound)")
    args = ap.parse_args()
    torch.set_num_threads(2)
    train_eps, test_eps = find_episodes(args.train), find_episodes(args.test)
    val_eps = find_episodes(args.val) if args.val else []
    overlap = {os.path.abspath(p) for p in train_eps} & {os.path.abspath(p) for p in test_eps + val_eps}
    if overlap:
        raise SystemExit(f"test / validation episodes overlap the training episodes: {sorted(overlap)[:3]}")
    t0 = time.time()
    if args.method == "labels":
        robot = load_robot(robot_ref_of(train_eps[0]))
        episodes = [load_episode(p, robot.joint_names) for p in train_eps]
        cfg = PseudoLabelConfig(episodes=train_eps, out=args.run, init=args.init, rounds=args.rounds, steps_per_round=args.steps, source=args.source, source_fraction=args.source_fraction, fill_weight=args.fill_weight, label_at=args.label_at, refine_rounds=args.refine_rounds, out_of_frame_weight=args.out_of_frame_weight)
        if args.lr:
            cfg.lr = args.lr
        r = selftrain_labels(cfg, episodes)
        with open(os.path.join(args.run, f"labels_{args.rounds - 1}.json")) as f:
            recs = json.load(f)
        print(f"self-training by pseudo-labels: {args.rounds} rounds x {args.steps} steps, {time.time() - t0:.0f} s; last round: " + ", ".join(f"{k} {sum(r.get(k, 0) for r in recs)}" for k in ("detected", "filled", "out_of_frame")) + f", {sum('skipped' in r for r in recs)} of {len(recs)} episodes without labels")
    else:
        w = args.pseudo_label_weight
        r = selftrain(SelfTrainConfig(episodes=train_eps, out=args.run, init=args.init, steps=args.steps, lr=args.lr or 5e-5, refine_first=w > 0, pseudo_label_weight=w, anchor_weight=1.0 if w > 0 else 0.0, train_backbone=not args.heads_only, mask_source="episode-ground-truth" if args.episode_masks else "model"))
        with open(os.path.join(args.run, "metrics.jsonl")) as f:
            used = [s for s in (json.loads(line) for line in f) if not s.get("skipped")]
        first, last = used[: max(1, len(used) // 10)], used[-max(1, len(used) // 10):]
        iou = lambda rows: sum(s["soft_iou"] for s in rows) / len(rows)  # noqa: E731
        print(f"self-training by silhouette: {r['steps']} steps on {r['episodes_used']} episodes, {time.time() - t0:.0f} s; soft IoU first 10% {iou(first):.3f}, last 10% {iou(last):.3f}")
    trained_on = set(model_metadata(r["model"])["selftrain_episodes"])
    assert not trained_on & {os.path.abspath(p) for p in test_eps + val_eps}
    print(f"{'model':>24} {'AUC':>7} {'mean ADD mm':>10} {'median ADD mm':>12} {'success':>9}")
    for name, data, eps in (("validation", args.val, val_eps), ("test", args.test, test_eps)):
        if not data:
            continue
        before = _scores(data, os.path.join(args.run, f"{name}_before"), args.init, args.baseline)
        after = evaluate(data, os.path.join(args.run, f"{name}_after"), ["batch"], r["model"], progress=False)
        with open(os.path.join(args.run, f"{name}_scores.json"), "w") as f:
            json.dump({"before": before["modes"]["batch"], "after": after["modes"]["batch"]}, f, indent=1)
        print(f"{name} episodes of the new domain: {len(eps)} ({after['modes']['batch']['frames']} frames), batch mode, ADD on DREAM keypoints")
        print(_row("before (starting model)", before))
        print(_row("after self-training", after))


if __name__ == "__main__":
    main()
