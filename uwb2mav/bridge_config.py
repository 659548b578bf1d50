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
    quiet_streams = false   # true: ask each vehicle to stop the messages the bridge does not read
                            # (SET_MESSAGE_INTERVAL -1); only on a port of the bridge's own, not one
                            # a router shares with a ground station; per vehicle overridable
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

Links are pymavlink connection strings with an explicit scheme (udpout:, udpin:, udp:, udpbcast:,
tcp:, tcpin:) or serial devices (/dev/ttyAMA0,921600); each vehicle and ground station has its own
link, and every system id (the bridge's included) is unique. The command line's ``--link NODE=SPEC``,
``--gcs SPEC`` and ``--baudrate`` are applied before these checks (``load_bridge_config``).
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

from uwb2mav.errors import ConfigError, OptionError
from uwb2mav.mavlink.mav import load_signing_key
from uwb2mav.network import Network, load_network
from uwb2mav.solver.calibration import Calibration, load_calibration
from uwb2mav.solver.tracking import TrackerConfig
from uwb2mav.tomlcheck import SERIAL_PREFIXES, Table, check_format, link_problem, load_toml

BRIDGE_FORMAT = "uwb2mav-bridge"
PROFILES = ("ardupilot", "px4")
MESSAGES = ("odometry", "vision_position_estimate")
HEIGHT_SOURCES = ("vehicle", "network")
ESTIMATORS = ("frame", "tracker")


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
    quiet_streams: bool = False
    """Ask the vehicle to stop the messages the bridge does not read (``StreamKeeper`` quiet)."""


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


def with_baudrate(spec: str, baudrate: int | None) -> str:
    """A serial link with ``baudrate`` appended when it names none; other links unchanged."""
    if baudrate is None or not spec.startswith(SERIAL_PREFIXES) or "," in spec:
        return spec
    return f"{spec},{baudrate}"


class _OptionTable(Table):
    """A table made from command-line options: its errors are usage errors naming the option."""

    def __init__(self, data: dict, option: str) -> None:
        super().__init__(data, "command line", option)

    def error(self, name: str, expected: str) -> ConfigError:
        return OptionError(f"{self.path}: {name}: expected {expected}")  # type: ignore[return-value]


def parse_link_override(text: str) -> tuple[int, str]:
    """``NODE=SPEC`` of ``--link`` as (node, spec); raises OptionError."""
    node, sep, spec = text.partition("=")
    if not sep or not node.strip().isdigit() or not spec:
        raise OptionError(f"--link: expected NODE=SPEC such as 1=udpout:127.0.0.1:14551, got {text!r}")
    return int(node), spec


def find_config(name: str = "bridge.toml") -> Path | None:
    """The first ``name`` in ./, $XDG_CONFIG_HOME/uwb2mav (~/.config/uwb2mav), /etc/uwb2mav."""
    for directory in config_search_path():
        candidate = directory / name
        if candidate.is_file():
            return candidate
    return None


def config_search_path() -> list[Path]:
    xdg = os.environ.get("XDG_CONFIG_HOME") or str(Path.home() / ".config")
    return [Path.cwd(), Path(xdg) / "uwb2mav", Path("/etc/uwb2mav")]


def load_bridge_config(path: str | Path, source_override: str | None = None, links: list[str] | None = None,
                       ground_stations: list[str] | None = None, baudrate: int | None = None) -> BridgeConfig:
    """Read a bridge config file (TOML, ``format = "uwb2mav-bridge"``) with its network and calibration.

    ``source_override`` replaces the file's ``source`` spec; ``links`` (``NODE=SPEC``, the CLI's
    ``--link``) replace a vehicle's link or add a vehicle for that node (system id from the network
    file); ``ground_stations`` (``--gcs``) add ground-station links; ``baudrate`` completes serial
    links that name none. Raises ``ConfigError`` naming the file (or the option) and key.
    """
    path = Path(path)
    root = Table(load_toml(path), str(path))
    check_format(root, BRIDGE_FORMAT, (1,))
    base = path.parent
    net_path = _path(base, root.str("network"))
    network = load_network(net_path)
    cal_name = root.str("calibration", None)
    calibration = load_calibration(_path(base, cal_name), network) if cal_name else None
    file_source = root.str("source", "ble://gatttool")
    source = source_override or file_source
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
    quiet = mav.bool("quiet_streams", False)
    key_name = mav.str("signing_key", None)
    key = load_signing_key(_path(base, key_name)) if key_name else None
    allow = mav.raw("allow_sysids", None)
    if allow is not None and (not isinstance(allow, list) or not all(isinstance(a, int) and 1 <= a <= 255
                                                                     for a in allow)):
        raise mav.error("allow_sysids", "a list of system ids 1..255")
    mav.reject_unknown()
    vehicle_tables = _with_link_overrides(root.tables("vehicles", optional=True), links or [])
    vehicles = []
    seen_nodes: set[int] = set()
    for vt in vehicle_tables:
        node = vt.int("node", lo=0, hi=network.n_nodes - 1)
        if node in seen_nodes:
            raise vt.error("node", f"one [[vehicles]] entry per node; node {node} appears twice")
        seen_nodes.add(node)
        default_sysid = network.nodes[node].mavlink_system_id
        sysid = vt.int("system_id", default_sysid, lo=1, hi=255)
        if sysid is None:
            raise vt.error("system_id", f"a system id (node {node} has no mavlink_system_id in "
                                        f"{network.source}); add one there or a system_id here")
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
        vehicles.append(VehicleLink(node, with_baudrate(vt.str("link"), baudrate), sysid, v_profile, v_message,
                                    height_source, takeoff,
                                    height_sigma, vt.bool("quiet_streams", quiet)))
        vt.reject_unknown()
    station_tables = root.tables("ground_stations", optional=True)
    station_tables += [_OptionTable({"link": spec}, f"--gcs {spec}") for spec in ground_stations or []]
    stations = []
    for gt in station_tables:
        stations.append(GroundStation(with_baudrate(gt.str("link"), baudrate),
                                      gt.float("rate_hz", 2.0, lo=0.1, hi=50.0)))
        gt.reject_unknown()
    root.reject_unknown()
    if not vehicles and not stations:
        raise root.error("vehicles", "at least one [[vehicles]] or [[ground_stations]] entry (or --link/--gcs)")
    _check_links(root, vehicle_tables, vehicles, station_tables, stations, system_id)
    return BridgeConfig(network, calibration, source, tuple(vehicles), tuple(stations), mode, loss, sigma, period,
                        staleness, system_id, heading, z_source, z_m, z_var, heartbeat, key,
                        frozenset(allow) if allow is not None else None, str(path), estimator, publish_hz,
                        tracking, static_nodes)


def _with_link_overrides(tables: list[Table], links: list[str]) -> list[Table]:
    """The [[vehicles]] tables with ``--link NODE=SPEC`` applied: a node's link replaced, or a vehicle added."""
    out = list(tables)
    for text in links:
        node, spec = parse_link_override(text)
        for i, vt in enumerate(out):
            if vt.data.get("node") == node:
                out[i] = _OptionTable({**vt.data, "link": spec}, f"--link {text} (with {vt.path} of {vt.source})")
                break
        else:
            out.append(_OptionTable({"node": node, "link": spec}, f"--link {text}"))
    return out


def _check_links(root: Table, vehicle_tables: list[Table], vehicles: list[VehicleLink],
                 station_tables: list[Table], stations: list[GroundStation], bridge_sysid: int) -> None:
    """Explicit link schemes, one vehicle per link, unique system ids (the bridge's own included)."""
    used: dict[str, str] = {}
    for table, link in [*zip(vehicle_tables, (v.link for v in vehicles), strict=True),
                        *zip(station_tables, (g.link for g in stations), strict=True)]:
        problem = link_problem(link)
        if problem is not None:
            raise table.error("link", problem)
        key = link.strip().lower()
        if key in used:
            raise table.error("link", f"one vehicle or ground station per link; {link!r} is also {used[key]} "
                                      "(pose messages carry no target: every autopilot on a link fuses all of them)")
        used[key] = table.key("link")
    sysids: dict[int, str] = {bridge_sysid: "mavlink.system_id (the bridge's own)"}
    for table, v in zip(vehicle_tables, vehicles, strict=True):
        if v.system_id in sysids:
            raise table.error("system_id", f"a system id unique on the MAVLink network; {v.system_id} (node "
                                           f"{v.node}) is also {sysids[v.system_id]}")
        sysids[v.system_id] = f"{table.key('system_id')} (node {v.node})"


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
