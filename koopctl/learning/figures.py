"""The learning curve: return and success rate against environment samples."""
from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Mapping, Optional, Sequence, Union


def plot_learning_curves(curves: Mapping[str, Any], path: Union[str, os.PathLike],
                         starts: Optional[Sequence[str]] = None, title: Optional[str] = None,
                         references: Optional[Mapping[str, float]] = None) -> Path:
    """Return (and success rate) against environment samples, one panel per evaluation start.

    Parameters
    ----------
    curves : mapping of label -> DataFrame
        Histories with ``env_samples`` and ``return_<start>`` (and optionally
        ``success_<start>``) columns: :attr:`LearningResult.history`, or an RL learner's
        evaluation during training in the same columns.
    path : path-like
        PNG to write.
    starts : sequence of str, optional
        The starts to plot (default: every ``return_<start>`` column of the first curve).
    references : mapping of label -> float, optional
        Horizontal reference lines (e.g. a target return) drawn on the first panel.
    """
    from ..plots import _plt, _save

    plt = _plt()
    first = next(iter(curves.values()))
    if starts is None:
        starts = [c[len("return_"):] for c in first.columns if c.startswith("return_")]
    fig, axes = plt.subplots(2, len(starts), figsize=(5.2 * len(starts), 6.4), sharex=True,
                             squeeze=False)
    for j, s in enumerate(starts):
        ax, ax2 = axes[0, j], axes[1, j]
        for label, h in curves.items():
            if f"return_{s}" not in h:
                continue
            line, = ax.plot(h["env_samples"], h[f"return_{s}"], marker="o", ms=3.5, lw=1.6,
                            label=label)
            if f"success_{s}" in h:
                ax2.plot(h["env_samples"], 100 * h[f"success_{s}"], marker="o", ms=3.5, lw=1.6,
                         color=line.get_color(), label=label)
        if j == 0:
            for name, v in (references or {}).items():
                ax.axhline(v, color="k", ls="--", lw=1.0)
                ax.annotate(name, (ax.get_xlim()[0], v), fontsize=7, va="bottom")
        ax.set_title(f"start '{s}'")
        ax.set_ylabel("mean evaluation return")
        ax2.set_ylabel("success rate (%)")
        ax2.set_xlabel("environment samples (training transitions)")
        ax2.set_ylim(-5, 105)
        for a in (ax, ax2):
            a.grid(True, alpha=0.3)
    axes[0, -1].legend(fontsize=8, loc="lower right")
    if title:
        fig.suptitle(title)
    fig.tight_layout()
    return _save(fig, path)
