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
    estimator = "frame"     # "frame": publish each frame solution (as before);
                            # "tracker": publish from the tracking filter (uwb2mav/solver/tracking.py)
                            # at publish_hz, predicted to the send time, with velocity; frame
                            # solutions still go out while the tracker has not converged
    publish_hz = 20.0       # tracker only: pose messages per vehicle per second, 10..50

    [tracking]              # tracker only; every key optional
    accel_psd_m2s3 = 0.6    # white-acceleration spectral density while manoeuvring, m^2/s^3
    hover_psd_m2s3 = 1e-6   # the same in straight flight (a hovering node's velocity is held at zero)
    gate_chi2 = 16.0        # innovation gate (chi-square, one dof): NLOS ranges beyond it are refused
    latency_s = 0.0         # range measurement time before its BLE receive time, every tag
    tag_latency_s = { "C4:0B:3A:1D:00:01" = 0.02 }   # per tag (BLE address), overrides latency_s
    static_nodes = [0]      # nodes that never move (tripod anchors): no velocity state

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

    [[ground_stations]]
    link = "udpout:127.0.0.1:14560"
    rate_hz = 2.0
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from pathlib import Path

from uwb2mav.mavlink.mav import load_signing_key
from uwb2mav.network import Network, load_network
from uwb2mav.solver.calibration import Calibration, load_calibration
from uwb2mav.solver.tracking import TrackerConfig
from uwb2mav.tomlcheck import Table, check_format, load_toml

BRIDGE_FORMAT = "uwb2mav-bridge"
PROFILES = ("ardupilot", "px4")
MESSAGES = ("odometry", "vision_position_estimate")
ESTIMATORS = ("frame", "tracker")


@dataclass(frozen=True)
class VehicleLink:
    node: int
    link: str
    system_id: int
    profile: str
    message: str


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
    estimator: str = "frame"
    publish_hz: float = 20.0
    tracking: TrackerConfig = field(default_factory=TrackerConfig)
    """sigma_m is replaced by the [localization] sigma_m when the bridge builds its tracker."""
    static_nodes: tuple[int, ...] = ()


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
    estimator = loc.str("estimator", "frame", choices=ESTIMATORS)
    publish_hz = loc.float("publish_hz", 20.0, lo=10.0, hi=50.0)
    loc.reject_unknown()
    tracking, static_nodes = _tracking(root.table("tracking", optional=True), network, sigma)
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
        vehicles.append(VehicleLink(node, vt.str("link"), sysid, v_profile, v_message))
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
                        frozenset(allow) if allow is not None else None, str(path), estimator, publish_hz,
                        tracking, static_nodes)


def _tracking(table: Table, network: Network, sigma_m: float) -> tuple[TrackerConfig, tuple[int, ...]]:
    """The [tracking] table (see the module docstring)."""
    latency = table.float("latency_s", 0.0, lo=0.0, hi=0.99)
    per_tag: dict[int, float] = {}
    raw = table.raw("tag_latency_s", None)
    if raw is not None:
        if not isinstance(raw, dict):
            raise table.error("tag_latency_s", 'a table of tag BLE address = seconds, e.g. {"C4:0B:...:01" = 0.02}')
        for address, value in raw.items():
            device = network.device_by_ble(str(address))
            if device is None or device.role != "tag":
                raise table.error(f"tag_latency_s.{address}", "the BLE address of a tag in the network file")
            if isinstance(value, bool) or not isinstance(value, int | float) or not 0.0 <= float(value) < 1.0:
                raise table.error(f"tag_latency_s.{address}", f"a latency in seconds in [0, 1), got {value!r}")
            per_tag[device.uwb_address] = float(value)
    static = table.raw("static_nodes", [])
    if not isinstance(static, list) or not all(isinstance(k, int) and 0 <= k < network.n_nodes for k in static):
        raise table.error("static_nodes", f"a list of node ids 0..{network.n_nodes - 1}")
    config = TrackerConfig(
        sigma_m=sigma_m,
        accel_psd_m2s3=table.float("accel_psd_m2s3", TrackerConfig.accel_psd_m2s3, lo=1e-6, hi=1e3),
        hover_psd_m2s3=table.float("hover_psd_m2s3", TrackerConfig.hover_psd_m2s3, lo=1e-12, hi=1e3),
        gate_chi2=table.float("gate_chi2", TrackerConfig.gate_chi2, lo=1.0, hi=1e4),
        latency_s=latency, tag_latency_s=per_tag)
    table.reject_unknown()
    return config, tuple(static)
