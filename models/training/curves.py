"""Loss curves of a training run: ``<output.dir>/metrics.jsonl`` (one JSON object per logged step) -> PNG."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np


def read_metrics(path: str | Path) -> list[dict]:
    """The logged steps of a run (the last record wins when a resumed run logged a step twice)."""
    by_step: dict[int, dict] = {}
    for line in Path(path).read_text().splitlines():
        if line.strip():
            rec = json.loads(line)
            by_step[int(rec["step"])] = rec
    return [by_step[k] for k in sorted(by_step)]


def plot_curves(metrics_path: str | Path, png: str | Path, *, title: str | None = None, smooth: int = 10) -> Path:
    """Plot every loss term (keys with 'loss', 'ce', 'kl' or 'lovasz' in the name) against the step, raw and
    as a running mean over ``smooth`` logged points, with the learning rate on a second axis."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    recs = read_metrics(metrics_path)
    if not recs:
        raise ValueError(f"{metrics_path}: no logged steps")
    steps = np.array([r["step"] for r in recs])
    keys = [k for k in recs[0] if any(t in k for t in ("loss", "ce", "kl", "lovasz")) and k != "lr"]
    fig, ax = plt.subplots(figsize=(9, 4.5))
    for k in keys:
        vals = np.array([r.get(k, np.nan) for r in recs], dtype=np.float64)
        (line,) = ax.plot(steps, vals, alpha=0.25, lw=0.8)
        if len(vals) >= smooth:
            kern = np.ones(smooth) / smooth
            ax.plot(steps[smooth - 1 :], np.convolve(vals, kern, mode="valid"), color=line.get_color(), lw=1.6, label=k)
        else:
            line.set_label(k)
    ax.set_xlabel("step")
    ax.set_ylabel("loss")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    if "lr" in recs[0]:
        ax2 = ax.twinx()
        ax2.plot(steps, [r["lr"] for r in recs], color="grey", ls="--", lw=1, label="lr")
        ax2.set_ylabel("learning rate")
    elapsed = recs[-1].get("elapsed_s")
    ax.set_title(
        title
        or f"{Path(metrics_path).parent.name}: {len(recs)} logged steps"
        + (f", {elapsed / 60:.0f} min" if elapsed else "")
    )
    ax.legend(fontsize=8, loc="upper right")
    fig.tight_layout()
    png = Path(png)
    png.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(png, dpi=110)
    plt.close(fig)
    return png
