"""Formation slots in the relative frame: x, y in metres, z up (altitude), one row per slot.

Every shape takes its size, a centre (x, y), a heading (rad, counter-clockwise from +x)
and an altitude, and checks that it can hold ``n`` vehicles at least ``min_separation_m``
apart.
"""

from __future__ import annotations

import math
import tomllib
from pathlib import Path

import numpy as np

from .errors import FormationError


def _finite(**values: float) -> None:
    for name, v in values.items():
        if not math.isfinite(v):
            raise FormationError(f"{name}: a finite number, got {v}")


def _place(local: np.ndarray, centre: tuple[float, float], heading_rad: float, altitude_m: float) -> np.ndarray:
    c, s = math.cos(heading_rad), math.sin(heading_rad)
    xy = local @ np.array([[c, s], [-s, c]]) + np.asarray(centre, dtype=float)
    return np.c_[xy, np.full(len(xy), float(altitude_m))]


def check_separation(slots: np.ndarray, min_separation_m: float) -> float:
    """Smallest horizontal distance between two slots; raises when below ``min_separation_m``."""
    if len(slots) < 2:
        return math.inf
    d = np.linalg.norm(slots[:, None, :2] - slots[None, :, :2], axis=-1) + np.eye(len(slots)) * 1e12
    smallest = float(d.min())
    if smallest < min_separation_m:
        i, j = np.unravel_index(np.argmin(d), d.shape)
        raise FormationError(f"slots {i} and {j} are {smallest:.2f} m apart, below the minimum separation "
                             f"{min_separation_m:.2f} m")
    return smallest


def _perimeter(n: int, length: float, width: float) -> np.ndarray:
    """n points evenly spaced round a length x width rectangle, starting at a corner."""
    corners = np.array([[0, 0], [length, 0], [length, width], [0, width], [0, 0]], dtype=float)
    seg = np.linalg.norm(np.diff(corners, axis=0), axis=1)
    total = seg.sum()
    out = []
    for k in range(n):
        d = k * total / n
        i = int(np.searchsorted(np.cumsum(seg), d, side="right"))
        i = min(i, 3)
        start = np.cumsum(np.r_[0, seg])[i]
        out.append(corners[i] + (corners[i + 1] - corners[i]) * (d - start) / seg[i])
    return np.array(out) - np.array([length / 2, width / 2])


def rectangle(n: int, length_m: float, width_m: float, centre: tuple[float, float] = (0.0, 0.0),
              heading_rad: float = 0.0, altitude_m: float = 0.0, min_separation_m: float = 1.0) -> np.ndarray:
    """``n`` >= 4 slots round a rectangle: the corners for 4, evenly round the perimeter beyond."""
    _finite(length_m=length_m, width_m=width_m, heading_rad=heading_rad, altitude_m=altitude_m, cx=centre[0],
            cy=centre[1])
    if n < 4:
        raise FormationError(f"a rectangle needs at least 4 vehicles, got {n}")
    if length_m <= 0 or width_m <= 0:
        raise FormationError(f"rectangle sides must be positive, got {length_m} x {width_m} m")
    if n == 4:
        local = np.array([[-1, -1], [1, -1], [-1, 1], [1, 1]]) * np.array([length_m / 2, width_m / 2])
    else:
        local = _perimeter(n, length_m, width_m)
    slots = _place(local, centre, heading_rad, altitude_m)
    check_separation(slots, min_separation_m)
    return slots


def square(n: int, side_m: float, centre: tuple[float, float] = (0.0, 0.0), heading_rad: float = 0.0,
           altitude_m: float = 0.0, min_separation_m: float = 1.0) -> np.ndarray:
    return rectangle(n, side_m, side_m, centre, heading_rad, altitude_m, min_separation_m)


def line(n: int, spacing_m: float, centre: tuple[float, float] = (0.0, 0.0), heading_rad: float = 0.0,
         altitude_m: float = 0.0, min_separation_m: float = 1.0) -> np.ndarray:
    _finite(spacing_m=spacing_m, heading_rad=heading_rad, altitude_m=altitude_m, cx=centre[0], cy=centre[1])
    if n < 1:
        raise FormationError(f"a line needs at least 1 vehicle, got {n}")
    local = np.c_[(np.arange(n) - (n - 1) / 2) * spacing_m, np.zeros(n)]
    slots = _place(local, centre, heading_rad, altitude_m)
    check_separation(slots, min_separation_m)
    return slots


def polygon(n: int, radius_m: float, centre: tuple[float, float] = (0.0, 0.0), heading_rad: float = 0.0,
            altitude_m: float = 0.0, min_separation_m: float = 1.0) -> np.ndarray:
    """A regular ``n``-gon (n >= 3) of circumradius ``radius_m``."""
    _finite(radius_m=radius_m, heading_rad=heading_rad, altitude_m=altitude_m, cx=centre[0], cy=centre[1])
    if n < 3:
        raise FormationError(f"a polygon needs at least 3 vehicles, got {n}")
    ang = 2 * np.pi * np.arange(n) / n
    slots = _place(np.c_[np.cos(ang), np.sin(ang)] * radius_m, centre, heading_rad, altitude_m)
    check_separation(slots, min_separation_m)
    return slots


def grid(n: int, spacing_m: float, columns: int | None = None, centre: tuple[float, float] = (0.0, 0.0),
         heading_rad: float = 0.0, altitude_m: float = 0.0, min_separation_m: float = 1.0) -> np.ndarray:
    _finite(spacing_m=spacing_m, heading_rad=heading_rad, altitude_m=altitude_m, cx=centre[0], cy=centre[1])
    cols = columns or math.ceil(math.sqrt(n))
    if cols < 1 or n < 1:
        raise FormationError(f"a grid needs at least one column and vehicle, got {cols} and {n}")
    rows = math.ceil(n / cols)
    k = np.arange(n)
    local = np.c_[(k % cols - (cols - 1) / 2) * spacing_m, (k // cols - (rows - 1) / 2) * spacing_m]
    slots = _place(local, centre, heading_rad, altitude_m)
    check_separation(slots, min_separation_m)
    return slots


def slots_from_file(path: str | Path, n: int, min_separation_m: float = 1.0) -> np.ndarray:
    """Slots from TOML: ``slots = [[x, y, z], ...]`` (metres, relative frame); at least n."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise FormationError(f"{path}: cannot read slots ({exc})") from None
    raw = data.get("slots")
    if not isinstance(raw, list) or not all(isinstance(s, list) and len(s) in (2, 3) for s in raw):
        raise FormationError(f"{path}: slots: a list of [x, y] or [x, y, z] in metres")
    slots = np.array([[*s, 0.0][:3] for s in raw], dtype=float)
    if not np.isfinite(slots).all():
        raise FormationError(f"{path}: slots: finite numbers")
    if len(slots) < n:
        raise FormationError(f"{path}: {len(slots)} slots cannot hold {n} vehicles")
    check_separation(slots, min_separation_m)
    return slots


def anchored(slots: np.ndarray, origin_slot: int, x_axis_slot: int) -> np.ndarray:
    """The same rigid formation moved and turned so that ``origin_slot`` is at (0, 0) and
    ``x_axis_slot`` on +x: slots consistent with a relative frame fixed by the vehicles in
    those two slots. Altitudes are kept; the shape is never mirrored."""
    out = np.array(slots, dtype=float)
    xy = out[:, :2] - out[origin_slot, :2]
    ang = math.atan2(xy[x_axis_slot, 1], xy[x_axis_slot, 0])
    c, s = math.cos(ang), math.sin(ang)
    out[:, :2] = xy @ np.array([[c, -s], [s, c]])
    out[origin_slot, :2] = 0.0
    out[x_axis_slot, 1] = 0.0
    return out
