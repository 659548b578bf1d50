"""True node layouts for simulations, in the relative frame (node 0 at the origin,
node 1 on +x, node 2 at y > 0), metres."""

from __future__ import annotations

import numpy as np

from uwb2mav.errors import ConfigError
from uwb2mav.solver.geometry import to_gauge


def layout(name: str, n_nodes: int, size_m: float = 3.0, seed: int = 0) -> np.ndarray:
    """(n_nodes, 2) positions. Names: square, rectangle, quadrilateral (the paper's three,
    four nodes), circle and random (any count)."""
    s = size_m
    if name in ("square", "rectangle", "quadrilateral") and n_nodes != 4:
        name = "circle" if n_nodes > 4 else name
    if name == "square" and n_nodes == 4:
        return np.array([[0, 0], [s, 0], [0, s], [s, s]], dtype=float)
    if name == "rectangle" and n_nodes == 4:
        return np.array([[0, 0], [1.5 * s, 0], [0, s], [1.5 * s, s]], dtype=float)
    if name == "quadrilateral" and n_nodes == 4:
        return np.array([[0, 0], [s, 0], [0.3 * s, 0.9 * s], [1.25 * s, 1.15 * s]], dtype=float)
    if name == "circle":
        ang = np.linspace(0, 2 * np.pi, n_nodes, endpoint=False) - np.pi / 2
        pts = np.c_[np.cos(ang), np.sin(ang)] * s
        return to_gauge(pts, 0, 1, 2 if n_nodes > 2 else 1)
    if name == "random":
        # dart throwing: uniform points no closer than min_gap, which leaves room for n of them
        rng = np.random.default_rng(seed)
        min_gap = 0.5 * s / np.sqrt(n_nodes)
        pts: list[np.ndarray] = []
        while len(pts) < n_nodes:
            p = rng.uniform(0, s, 2)
            if all(np.hypot(*(p - q)) >= min_gap for q in pts):
                pts.append(p)
        return to_gauge(np.array(pts), 0, 1, 2 if n_nodes > 2 else 1)
    raise ConfigError("<layout>", "layout", f"square, rectangle, quadrilateral, circle or random, got {name!r}")
