"""Figures, with matplotlib from the ``plot`` extra imported only when drawing."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from uwb2mav.errors import Uwb2MavError

INSTALL_HINT = "plots need matplotlib: pip install 'uwb2mav[plot]'"


class PlotUnavailable(Uwb2MavError):
    """matplotlib is not installed."""


def pyplot() -> Any:
    """matplotlib.pyplot on the Agg backend (files, no screen)."""
    try:
        import matplotlib
    except ImportError:
        raise PlotUnavailable(INSTALL_HINT) from None
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def calibration_curves(rows: dict[str, tuple[list[float], list[float], float, float]], path: str | Path) -> Path:
    """The paper's calibration figure: mean measured versus reference distance per pair, with
    the fitted line. ``rows`` maps a pair label to (references, means, slope, intercept)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    for label, (refs, means, slope, intercept) in rows.items():
        line = ax.plot(refs, means, "o", label=label)[0]
        lo, hi = min(refs), max(refs)
        ax.plot([lo, hi], [slope * lo + intercept, slope * hi + intercept], "-", color=line.get_color())
    ax.set_xlabel("reference distance d_r (m)")
    ax.set_ylabel("mean measured distance d_m (m)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return Path(path)
