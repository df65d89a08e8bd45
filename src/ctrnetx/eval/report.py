"""Evaluation reports: per-frame CSV, metrics JSON, the ADD-threshold curve and a Markdown page."""

from __future__ import annotations

import csv
import io
import os

import numpy as np

from ctrnetx.data.io import write_atomic_bytes, write_json
from ctrnetx.eval.metrics import summarize_add

CSV_FIELDS = ["episode", "image", "mode", "success", "add_m", "rotation_deg", "translation_m", "keypoints_used", "visible_parts"]


def write_per_frame_csv(path: str, rows: list[dict]) -> None:
    buf = io.StringIO()
    w = csv.DictWriter(buf, fieldnames=CSV_FIELDS, lineterminator="\n", extrasaction="ignore")
    w.writeheader()
    for r in rows:
        w.writerow({k: (f"{r[k]:.6g}" if isinstance(r.get(k), float) else r.get(k)) for k in CSV_FIELDS})
    write_atomic_bytes(path, buf.getvalue().encode())


def read_per_frame_csv(path: str) -> list[dict]:
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def plot_add_curves(path: str, curves: dict[str, np.ndarray], max_threshold_m: float = 0.1) -> None:
    """Fraction of frames with ADD below each threshold, one line per method, as a PNG."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = np.linspace(0, max_threshold_m, 501)
    fig, ax = plt.subplots(figsize=(5.5, 3.8), dpi=120)
    for name, add in curves.items():
        a = np.asarray(add, dtype=float)
        frac = (a[None, :] < t[:, None]).mean(1) if len(a) else np.zeros_like(t)
        s = summarize_add(a)
        ax.plot(t * 1000, frac, label=f"{name} (AUC {s['auc_add'] * 100:.1f})")
    ax.set_xlabel("ADD threshold (mm)")
    ax.set_ylabel("fraction of frames")
    ax.set_xlim(0, max_threshold_m * 1000)
    ax.set_ylim(0, 1.0)
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    fig.tight_layout()
    tmp = path + ".tmp.png"
    fig.savefig(tmp)
    plt.close(fig)
    os.replace(tmp, path)


def markdown_table(rows: list[dict], columns: list[tuple[str, str]]) -> str:
    head = "| " + " | ".join(title for _, title in columns) + " |"
    sep = "|" + "|".join("---" for _ in columns) + "|"
    body = ["| " + " | ".join(str(r.get(key, "")) for key, _ in columns) + " |" for r in rows]
    return "\n".join([head, sep, *body])


def write_report(out_dir: str, title: str, metrics: dict, command: str, gallery: list[tuple[str, str]]) -> str:
    """One-page Markdown report next to metrics.json, per_frame.csv and add_curve.png."""
    lines = [f"# {title}", "", f"Command: `{command}`", "", "## Metrics", ""]
    rows = []
    for mode, m in metrics["modes"].items():
        rows.append({
            "mode": mode,
            "auc": f"{m['auc_add'] * 100:.1f}",
            "auc_ctrnet": f"{m['auc_add_ctrnet'] * 100:.1f}",
            "mean": f"{m['mean_add_m'] * 1000:.1f}",
            "median": f"{m['median_add_m'] * 1000:.1f}",
            "success": f"{m['success_rate'] * 100:.0f}%",
            "rot": f"{m.get('median_rotation_deg', float('nan')):.2f}",
            "trans": f"{m.get('median_translation_m', float('nan')) * 1000:.1f}",
            "frames": m["frames"],
        })
    lines.append(markdown_table(rows, [("mode", "mode"), ("auc", "AUC ADD (DREAM)"), ("auc_ctrnet", "AUC (successes only)"), ("mean", "mean ADD mm"), ("median", "median ADD mm"), ("success", "frames with a pose"), ("rot", "median rot deg"), ("trans", "median trans mm"), ("frames", "frames")]))
    lines += ["", "![ADD curve](add_curve.png)", "", "## Best and worst", ""]
    for caption, rel in gallery:
        lines.append(f"**{caption}**  \n![{caption}]({rel})\n")
    lines += ["", "Per-frame values: `per_frame.csv`; all numbers: `metrics.json`."]
    path = os.path.join(out_dir, "report.md")
    write_atomic_bytes(path, ("\n".join(lines) + "\n").encode())
    write_json(os.path.join(out_dir, "metrics.json"), metrics)
    return path
