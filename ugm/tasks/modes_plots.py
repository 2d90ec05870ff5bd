"""The modes benchmark's picture (matplotlib, Agg, imported on use), as PNG bytes: the stop times against 100 ms,
what the sequences did, and the approaches among 1-4 boxes."""

from __future__ import annotations

import io

import numpy as np

from .modes_bench import Tally

__all__ = ["bench_figure"]


def bench_figure(t: Tally, *, seed: int) -> bytes:
    """Three panels: abort and dead-man stop times, per-sequence transitions / refusals / unexpected, and per
    approach trial the boxes and the outcome."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axs = plt.subplots(1, 3, figsize=(15, 4.6))
    fig.subplots_adjust(left=0.05, right=0.99, top=0.86, bottom=0.2, wspace=0.28)
    ax = axs[0]
    for k, (v, c) in enumerate(((t.abort_ms, "#9467bd"), (t.deadman_ms, "#1f77b4"))):
        x = k + np.linspace(-0.25, 0.25, max(len(v), 1))[: len(v)]
        ax.plot(x, v, "o", color=c, ms=4, alpha=0.8)
    ax.axhline(100.0, color="#d62728", lw=1.2, label="target 100 ms")
    ax.set_xticks([0, 1], [f"abort ({len(t.abort_ms)})", f"dead-man ({len(t.deadman_ms)})"])
    ax.set_ylabel("trigger to stopped (ms, simulated)")
    ax.legend(fontsize=8)
    ax.set_title("every stop under way", fontsize=10)
    ax = axs[1]
    seqs = [s for s in t.sequences if "task" in s]
    x = np.arange(len(seqs))
    ax.bar(x - 0.27, [s["transitions"] for s in seqs], 0.27, label="transitions", color="#2ca02c")
    ax.bar(x, [s["refused_as_expected"] for s in seqs], 0.27, label="refused as expected", color="#aec7e8")
    ax.bar(x + 0.27, [s["unexpected"] for s in seqs], 0.27, label="unexpected", color="#d62728")
    ax.set_xticks(x, [f"{k + 1} {s['task']}" for k, s in enumerate(seqs)], rotation=40, fontsize=8)
    ax.set_ylabel("count")
    ax.legend(fontsize=8)
    ax.set_title("random sequences", fontsize=10)
    ax = axs[2]
    ap = t.approaches
    x = np.arange(len(ap))
    col = ["#2ca02c" if a["success"] else ("#bbbbbb" if not a["plan_exists"] else "#d62728") for a in ap]
    ax.bar(x, [a["n_boxes"] for a in ap], color=col)
    for k, a in enumerate(ap):
        if a.get("collision"):
            ax.text(k, a["n_boxes"] + 0.1, "hit", ha="center", fontsize=7, color="#d62728")
    ax.set_xticks(x, [f"{a['task'][0]}{k + 1}" for k, a in enumerate(ap)], fontsize=8)
    ax.set_xlabel("trial (v: valve, c: board)", fontsize=8)
    ax.set_ylabel("boxes")
    from matplotlib.patches import Patch

    keys = (("#2ca02c", "grasped, no collision"), ("#d62728", "failed"), ("#bbbbbb", "no plan exists"))
    ax.legend(handles=[Patch(color=c, label=lab) for c, lab in keys], fontsize=7, loc="upper left")
    ax.set_ylim(0, 5.2)
    ax.set_title("approaches among marker-placed boxes", fontsize=10)
    fig.suptitle(f"ugm bench modes (seed {seed}), simulated time", fontsize=12)
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90)
    plt.close(fig)
    return buf.getvalue()
