"""Figures of evaluation results (matplotlib, no display needed)."""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use('Agg')
import matplotlib.pyplot as plt  # after choosing the non-interactive backend
import numpy as np

from fmap_vpr.metrics import PRCurve


def plot_pr_curves(curves: dict[str, PRCurve], path: str | Path, title: str = '') -> None:
    """Save PR curves ({label: PRCurve}) as a PNG."""
    fig, ax = plt.subplots(figsize=(5, 4), dpi=120)
    for label, curve in curves.items():
        order = np.argsort(curve.recall, kind='stable')
        ax.plot(curve.recall[order], curve.precision[order],
                label=f'{label} (max F1 {curve.max_f1:.2f})')
    ax.set_xlabel('recall')
    ax.set_ylabel('precision')
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1.02)
    ax.grid(alpha=0.3)
    ax.legend(loc='lower left')
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
