"""uwb2mav: relative UWB localization of DWM1001 nodes, bridged to MAVLink."""

from __future__ import annotations

__version__ = "0.1.0"

__all__ = ["__version__"]
