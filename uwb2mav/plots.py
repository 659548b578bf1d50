"""Figures, with matplotlib from the ``plot`` extra imported only when drawing."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from uwb2mav.errors import Uwb2MavError

INSTALL_HINT = "plots need matplotlib: pip install 'uwb2mav[plot]'"


class PlotUnavailable(Uwb2MavError):
    """matplotlib is not installed."""


def pyplot(interactive: bool = False) -> Any:
    """matplotlib.pyplot: on the Agg backend (files, no screen), or with ``interactive`` on the
    default screen backend, refused (PlotUnavailable) when only a file backend is available."""
    try:
        import matplotlib
    except ImportError:
        raise PlotUnavailable(INSTALL_HINT) from None
    if not interactive:
        matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    if interactive and plt.get_backend().lower() in ("agg", "pdf", "ps", "svg", "cairo", "template"):
        raise PlotUnavailable(f"no screen backend for live plots (matplotlib backend {plt.get_backend()!r}; "
                              "install a GUI toolkit such as python3-tk)")
    return plt


def calibration_curves(rows: dict[str, tuple[list[float], list[float], float, float]], path: str | Path) -> Path:
    """The paper's calibration figure: mean measured versus reference distance per pair, with
    the fitted line and the line y = x (an unbiased ranging). ``rows`` maps a pair label to
    (references, means, slope, intercept)."""
    plt = pyplot()
    fig, ax = plt.subplots(figsize=(6, 4.5))
    every = [v for refs, means, _, _ in rows.values() for v in (*refs, *means)]
    if every:
        lo, hi = min(every), max(every)
        ax.plot([lo, hi], [lo, hi], color="grey", lw=1.0, ls=":", label="y = x (no bias)", zorder=0)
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
