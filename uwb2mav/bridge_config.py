"""The bridge config file (TOML). Paths are relative to the config file.

::

    format = "uwb2mav-bridge"
    version = 1
    network = "paper-square.toml"
    calibration = "paper-calibration.toml"   # optional
    source = "ble://gatttool"

    [localization]
    mode = "joint"          # or "seed"
    loss = "linear"         # soft_l1, huber, cauchy, arctan
    sigma_m = 0.03          # one range's standard deviation, metres (pairs ranged both ways average to less)
    period_s = 0.1          # one frame (and one pose message per vehicle) per period
    staleness_s = 0.15

    [mavlink]
    system_id = 245         # the bridge's own id; component 191
    profile = "ardupilot"   # or "px4"; per vehicle overridable
    message = "odometry"    # ardupilot only: or "vision_position_estimate"
    heading_deg = 0.0       # bearing of the origin -> x-axis line, clockwise from north
    z_source = "fixed"      # or "vehicle": the vehicle's own LOCAL_POSITION_NED z
    z_m = 0.0               # fixed altitude above the frame, metres (z up)
    z_variance_m2 = 0.01
    heartbeat_hz = 1.0
    signing_key = "mav.key" # optional: 32 bytes or 64 hex digits; every link signs
    allow_sysids = [1, 2]   # optional: accept messages only from these system ids

    [[vehicles]]
    node = 1
    link = "udpout:127.0.0.1:14551"
    system_id = 2           # default: the node's mavlink_system_id in the network file
    height_source = "vehicle"  # or "network": the node's height_m/z from the network file
    takeoff_height_m = 0.15 # the tag's height when the vehicle stands at its take-off point
                            # (default: the node's height in the network file, else 0)
    height_sigma_m = 0.1    # standard deviation of the live height, metres

    [[ground_stations]]
    link = "udpout:127.0.0.1:14560"
    rate_hz = 2.0

Heights (metres, z up, the datum of the network file's heights): with ``height_source =
"vehicle"`` a vehicle's node is at ``takeoff_height_m - LOCAL_POSITION_NED.z`` (the autopilot's
z is relative to where its height was zeroed, its take-off point, and points down), from
the latest LOCAL_POSITION_NED on its link; until one arrives it is taken to stand at its
take-off point. Every other node's height is the network file's. Slant ranges are reduced to
horizontal with these heights before the 2-D solve (``uwb2mav.solver.heights``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from uwb2mav.mavlink.mav import load_signing_key
from uwb2mav.network import Network, load_network
from uwb2mav.solver.calibration import Calibration, load_calibration
from uwb2mav.tomlcheck import Table, check_format, load_toml

BRIDGE_FORMAT = "uwb2mav-bridge"
PROFILES = ("ardupilot", "px4")
MESSAGES = ("odometry", "vision_position_estimate")
HEIGHT_SOURCES = ("vehicle", "network")


@dataclass(frozen=True)
class VehicleLink:
    node: int
    link: str
    system_id: int
    profile: str
    message: str
    height_source: str = "vehicle"
    """'vehicle' (live, from LOCAL_POSITION_NED) or 'network' (the network file's height)."""
    takeoff_height_m: float | None = None
    """Height of the node when the vehicle stands at its take-off point, metres; None: the
    node's height in the network file."""
    height_sigma_m: float = 0.1
    """Standard deviation of the live height, metres."""


@dataclass(frozen=True)
class GroundStation:
    link: str
    rate_hz: float = 2.0


@dataclass(frozen=True)
class BridgeConfig:
    network: Network
    calibration: Calibration | None
    source: str
    vehicles: tuple[VehicleLink, ...]
    ground_stations: tuple[GroundStation, ...] = ()
    mode: str = "joint"
    loss: str = "linear"
    sigma_m: float = 0.03
    period_s: float = 0.1
    staleness_s: float = 0.15
    system_id: int = 245
    heading_rad: float = 0.0
    z_source: str = "fixed"
    z_m: float = 0.0
    z_variance_m2: float = 0.01
    heartbeat_hz: float = 1.0
    signing_key: bytes | None = field(default=None, repr=False)
    allow_sysids: frozenset[int] | None = None
    path: str = "<memory>"


def _path(base: Path, value: str) -> Path:
    p = Path(value)
    return p if p.is_absolute() else base / p


def load_bridge_config(path: str | Path, source_override: str | None = None) -> BridgeConfig:
    """Read a bridge config file (TOML, ``format = "uwb2mav-bridge"``) with its network and calibration.

    ``source_override`` replaces the file's ``source`` spec. Raises ``ConfigError`` naming the file and key.
    """
    path = Path(path)
    root = Table(load_toml(path), str(path))
    check_format(root, BRIDGE_FORMAT, (1,))
    base = path.parent
    net_path = _path(base, root.str("network"))
    network = load_network(net_path)
    cal_name = root.str("calibration", None)
    calibration = load_calibration(_path(base, cal_name), network) if cal_name else None
    source = source_override or root.str("source", "ble://gatttool")
    loc = root.table("localization", optional=True)
    mode = loc.str("mode", "joint", choices=("joint", "seed"))
    loss = loc.str("loss", "linear", choices=("linear", "soft_l1", "huber", "cauchy", "arctan"))
    sigma = loc.float("sigma_m", 0.03, lo=1e-4, hi=5.0)
    period = loc.float("period_s", 0.1, lo=0.01, hi=10.0)
    staleness = loc.float("staleness_s", 0.15, lo=0.01, hi=10.0)
    loc.reject_unknown()
    mav = root.table("mavlink", optional=True)
    system_id = mav.int("system_id", 245, lo=1, hi=255)
    profile = mav.str("profile", "ardupilot", choices=PROFILES)
    message = mav.str("message", "odometry", choices=MESSAGES)
    heading = math.radians(mav.float("heading_deg", 0.0, lo=-360.0, hi=360.0))
    z_source = mav.str("z_source", "fixed", choices=("fixed", "vehicle"))
    z_m = mav.float("z_m", 0.0)
    z_var = mav.float("z_variance_m2", 0.01, lo=0.0)
    heartbeat = mav.float("heartbeat_hz", 1.0, lo=0.0, hi=50.0)
    key_name = mav.str("signing_key", None)
    key = load_signing_key(_path(base, key_name)) if key_name else None
    allow = mav.raw("allow_sysids", None)
    if allow is not None and (not isinstance(allow, list) or not all(isinstance(a, int) and 1 <= a <= 255
                                                                     for a in allow)):
        raise mav.error("allow_sysids", "a list of system ids 1..255")
    mav.reject_unknown()
    vehicles = []
    seen_nodes: set[int] = set()
    for vt in root.tables("vehicles", optional=True):
        node = vt.int("node", lo=0, hi=network.n_nodes - 1)
        if node in seen_nodes:
            raise vt.error("node", f"one [[vehicles]] entry per node; node {node} appears twice")
        seen_nodes.add(node)
        default_sysid = network.nodes[node].mavlink_system_id
        sysid = vt.int("system_id", default_sysid, lo=1, hi=255)
        if sysid is None:
            raise vt.error("system_id", "a system id (the network file gives none for this node)")
        v_profile = vt.str("profile", profile, choices=PROFILES)
        v_message = vt.str("message", message, choices=MESSAGES)
        if v_profile == "px4" and v_message != "odometry":
            raise vt.error("message", "'odometry' for PX4 (it ignores VISION_POSITION_ESTIMATE in this set-up)")
        height_source = vt.str("height_source", "vehicle", choices=HEIGHT_SOURCES)
        takeoff = vt.float("takeoff_height_m", None, lo=-1000.0, hi=10000.0)
        height_sigma = vt.float("height_sigma_m", 0.1, lo=0.0, hi=100.0)
        if height_source == "network" and (takeoff is not None or vt.has("height_sigma_m")):
            raise vt.error("takeoff_height_m" if takeoff is not None else "height_sigma_m",
                           "no live-height key with height_source = 'network' (the network file gives the height)")
        vehicles.append(VehicleLink(node, vt.str("link"), sysid, v_profile, v_message, height_source, takeoff,
                                    height_sigma))
        vt.reject_unknown()
    stations = []
    for gt in root.tables("ground_stations", optional=True):
        stations.append(GroundStation(gt.str("link"), gt.float("rate_hz", 2.0, lo=0.1, hi=50.0)))
        gt.reject_unknown()
    root.reject_unknown()
    if not vehicles and not stations:
        raise root.error("vehicles", "at least one [[vehicles]] or [[ground_stations]] entry")
    return BridgeConfig(network, calibration, source, tuple(vehicles), tuple(stations), mode, loss, sigma, period,
                        staleness, system_id, heading, z_source, z_m, z_var, heartbeat, key,
                        frozenset(allow) if allow is not None else None, str(path))
