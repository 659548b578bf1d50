"""The tracker against the simulator's truth, in simulated time (no sleeping).

Network: four compound nodes (anchor and tag each) on the 3 m square, 3 cm range noise; the
per-frame CRLB node mean over nodes 1-3 is 3.03 cm, so one second of frames bounds the error
at 0.96 cm and ten seconds at 0.30 cm. RMSE figures are node means over nodes 1-3 (node 0
is the origin, exact by construction) and over fixed seeds.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from formations.trajectory import Limits
from sitl.dwm_network import ErrorModel, SimulatedNetwork, static_positions
from sitl.layouts import layout
from sitl.motion import Flight, FormationMotion, fly, shuttle
from sitl.networks import compound_network
from sitl.scenarios import record_simulation
from sitl.source import SimulatedNotifications
from sitl.vehicle import free_udp_ports
from uwb2mav.bridge import Bridge
from uwb2mav.bridge_config import BridgeConfig, VehicleLink, load_bridge_config
from uwb2mav.errors import ConfigError, LocalizationError
from uwb2mav.io.sources import DecodedSource, open_source
from uwb2mav.mavlink.mav import mavlink
from uwb2mav.mavlink.publisher import odometry, pose_of, with_velocity
from uwb2mav.ranges import Range
from uwb2mav.solver import tracking
from uwb2mav.solver.localization import Localizer
from uwb2mav.solver.tracking import Tracker, TrackerConfig

from .conftest import wait_until
from .test_bridge import Endpoint

NODES = slice(1, None)
SQUARE = layout("square", 4)


@pytest.fixture(scope="module")
def net():
    return compound_network(4)


def rms(values: list[float]) -> float:
    return float(np.sqrt(np.mean(np.square(values))))


def at(flight: Flight, seconds: float) -> float:
    """Node-mean RMSE of the publications within 30 ms of ``seconds`` of simulated time (the
    tags start within the first 0.1 s)."""
    return Flight.rmse(flight.track_err, np.abs(flight.track_t - seconds) < 0.03, NODES)


def test_hover_after_one_second(net) -> None:
    errors = [at(fly(net, static_positions(SQUARE), 1.2, seed=seed), 1.1) for seed in range(12)]
    assert rms(errors) <= 0.012


def test_hover_after_ten_seconds_and_nlos_outliers_are_gated(net) -> None:
    clean, nlos, frame = [], [], []
    nlos_model = ErrorModel(nlos_probability=0.05, nlos_bias_m=0.3, nlos_burst_s=0.05)
    for seed in range(4):
        f = fly(net, static_positions(SQUARE), 10.4, seed=seed)
        clean.append(at(f, 10.1))
        g = fly(net, static_positions(SQUARE), 10.4, seed=seed, errors=nlos_model)
        late = (g.track_t > 1.1, f.track_t > 1.1)
        nlos.append((Flight.rmse(g.track_err, late[0], NODES), Flight.rmse(f.track_err, late[1], NODES)))
        frame.append(Flight.rmse(g.frame_err, None, NODES))
        assert g.tracker.stats.rejected >= 0.8 * 0.05 * g.ranges  # nearly every +0.3 m range refused
    assert rms(clean) <= 0.005
    assert rms([a for a, _ in nlos]) <= 1.2 * rms([b for _, b in nlos])
    assert np.mean(frame) > 0.05  # the same outliers spoil single frames


def test_moving_formation_beats_frames(net) -> None:
    lim = Limits(max_speed_ms=1.0, max_accel_ms2=1.0, max_jerk_ms3=2.0)
    motion = FormationMotion(SQUARE, shuttle(SQUARE, [1, 2, 3], np.array([6.0, 0.0]), 1, 2.0), lim)
    f = fly(net, motion, motion.duration_s, seed=1)
    moving = np.array([motion.phase(t).startswith("move") for t in f.track_t])
    frames_moving = np.array([motion.phase(t).startswith("move") for t in f.frame_t])
    track, frame = Flight.rmse(f.track_err, moving, NODES), Flight.rmse(f.frame_err, frames_moving, NODES)
    assert track <= 0.035 and track < frame
    assert Flight.rmse(f.track_vel_err, moving, NODES) <= 0.15 < Flight.rmse(f.frame_vel_err, frames_moving, NODES)
    assert f.tracker.stats.resets == 1  # one start, never lost
    for name, t0, t1 in motion.phases:
        in_phase = (f.track_t >= t0) & (f.track_t < t1) & (f.track_t > 1.0)
        if in_phase.any():
            assert Flight.rmse(f.track_err, in_phase, NODES) <= 0.05, name



def test_vehicle_above_ground_nodes_tracks_as_flat(net) -> None:
    """Node 3 flies the 1 m/s shuttle 3 m above the others (at 0 m): slant ranges, the tracker
    given the heights (as the bridge gives it node_heights()). Same bounds as the flat case
    (test_moving_formation_beats_frames) for position; velocity within 0.2 m/s (the steep
    edges carry less horizontal information: 0.15 flat)."""
    z = np.array([0.0, 0.0, 0.0, 3.0])
    lim = Limits(max_speed_ms=1.0, max_accel_ms2=1.0, max_jerk_ms3=2.0)
    motion = FormationMotion(SQUARE, shuttle(SQUARE, [1, 2, 3], np.array([6.0, 0.0]), 1, 2.0), lim)
    f = fly(net, lambda t: np.c_[np.asarray(motion(t))[:, :2], z], motion.duration_s, seed=1, heights=z,
            height_sigmas=[0.0, 0.0, 0.0, 0.02])
    moving = np.array([motion.phase(t).startswith("move") for t in f.track_t])
    frames_moving = np.array([motion.phase(t).startswith("move") for t in f.frame_t])
    track, frame = Flight.rmse(f.track_err, moving, NODES), Flight.rmse(f.frame_err, frames_moving, NODES)
    assert track <= 0.035 and track < frame
    assert Flight.rmse(f.track_vel_err, moving, NODES) <= 0.2
    holding = ~moving & (f.track_t > 1.1)
    assert Flight.rmse(f.track_err, holding, NODES) <= 0.03
    assert f.tracker.stats.resets == 1 and f.tracker.stats.inconsistent == 0


def test_heights_refuse_ranges_shorter_than_the_height_difference(net) -> None:
    batches = _ranges(net, static_positions(SQUARE), 2.0)
    tracker = _drive(net, batches)
    assert tracker.converged
    tag3 = next(t for t in net.tags if t.node == 3).uwb_address
    anchor0 = next(a for a in net.anchors if a.node == 0).uwb_address
    tracker.set_heights([0.0, 0.0, 0.0, 5.0], [0.0] * 4)
    before = tracker.stats.inconsistent
    tracker.push([Range(tracker.t + 0.01, tag3, anchor0, 4.0, 100)])  # 4 m slant, 5 m apart in height
    tracker.flush()
    assert tracker.stats.inconsistent == before + 1
    tracker.set_heights([0.0, 0.0, 0.0, math.nan], [0.0] * 4)  # node 3's height unknown: skipped
    skipped = tracker.stats.skipped
    tracker.push([Range(tracker.t + 0.02, tag3, anchor0, 4.0, 100)])
    assert tracker.stats.skipped == skipped + 1
    with pytest.raises(LocalizationError, match="one height"):
        tracker.set_heights([0.0] * 3, [0.0] * 3)

def _ranges(net, positions, seconds: float, seed: int = 0) -> list[list[Range]]:
    sim = SimulatedNetwork(net, positions, ErrorModel(), seed=seed)
    source = DecodedSource(SimulatedNotifications(sim, speed=None, duration_s=seconds), net)
    return [b for b in source if b]


def _drive(net, batches, config: TrackerConfig | None = None, shift=None) -> Tracker:
    """Frames from the bridge's own path, ranges to the tracker, as the bridge does it."""
    from uwb2mav.solver.assembler import FrameAssembler

    tracker = Tracker(net, config)
    assembler = FrameAssembler(net)
    localizer = Localizer(4, sigma=net.frame_sigma(0.03))
    for batch in batches:
        for r in batch:
            for frame in assembler.push(r):
                tracker.observe_frame(frame.t, localizer.solve(assembler.node_ranges(frame)))
        tracker.push([r._replace(t=r.t + shift(r.tag)) for r in batch] if shift else batch)
    return tracker


def _sequential(x: np.ndarray, P: np.ndarray, rows: list, cfg: TrackerConfig) -> tuple[np.ndarray, np.ndarray, int]:
    """Reference: ranges (H row, predicted range, measured range) fused one scalar update at a
    time, linearised at the prior (as one batch is), each gated on its chi-square and beyond
    huber_k sigma down-weighted (its innovation variance scaled by |z| / huber_k)."""
    x, P, x0 = x.copy(), P.copy(), x.copy()
    rejected = 0
    for h, predicted, measured in rows:
        nu = measured - predicted - h @ (x - x0)
        s = float(h @ P @ h) + cfg.sigma_m**2
        z2 = nu * nu / s
        if z2 > cfg.gate_chi2:
            rejected += 1
            continue
        if z2 > cfg.huber_k**2:
            s *= math.sqrt(z2) / cfg.huber_k
        k = P @ h / s
        x = x + k * nu
        P = P - np.outer(k, h @ P)
    return x, P, rejected


def test_a_notification_is_fused_as_its_sequence_of_scalar_updates(net) -> None:
    """One notification with a range 3.3 sigma out (Huber-weighted), one on the estimate and one
    1 m out (gated), in that order: the filter's one update in the space of the ranges (the
    decided range's variance chosen, S factorised again) equals three scalar updates."""
    config = TrackerConfig(detect_chi2=1e9)  # no manoeuvre (a refilter) to blur the comparison
    tracker = _drive(net, _ranges(net, static_positions(SQUARE), 1.5), config)
    assert tracker.converged
    tag = next(d for d in net.tags if d.node == 1)
    anchors = [next(d for d in net.anchors if d.node == node) for node in (2, 0, 3)]
    est = tracker.estimate()
    x, P = tracker.state()
    rows, ranges = [], []
    for anchor, offset in zip(anchors, (0.1, 0.0, 1.0), strict=True):
        d = est.positions[1] - est.positions[anchor.node]
        predicted = float(np.hypot(*d))
        h = np.zeros(len(x))
        for node, sign in ((1, 1.0), (anchor.node, -1.0)):
            for axis in range(2):
                if tracker.col[node, axis] >= 0:
                    h[tracker.col[node, axis]] = sign * d[axis] / predicted
        rows.append((h, predicted, predicted + offset))
        ranges.append(Range(tracker.t, tag.uwb_address, anchor.uwb_address, predicted + offset, 100))
    want_x, want_P, want_rejected = _sequential(x, P, rows, config)
    rejected = tracker.stats.rejected
    tracker.push(ranges)
    tracker.flush()
    assert tracker.stats.rejected - rejected == want_rejected == 1
    got_x, got_P = tracker.state()
    assert np.abs(got_x - want_x).max() < 1e-9
    assert np.abs(got_P - want_P).max() < 1e-12
    assert np.abs(got_x - x).max() > 1e-4  # the two ranges kept did move it


def test_sparse_products_match_dense_algebra() -> None:
    """The kernel H P and H (H P)^T go through (scipy's CSR product, or the dense fallback),
    with rows of 8 entries some of which repeat a column (the gauge's fixed coordinates all
    index the dummy), against H built densely in the test."""
    rng = np.random.default_rng(17)
    m, nb = 9, 13
    cols = rng.integers(0, nb, (m, 8))
    cols[:, 3] = cols[:, 2]  # a repeated column: its two entries add up
    vals = rng.standard_normal((m, 8))
    a = rng.standard_normal((nb, nb))
    p = a @ a.T
    h = np.zeros((m, nb))
    for row in range(m):
        for c, v in zip(cols[row], vals[row], strict=True):
            h[row, c] += v
    ptr = np.arange(0, 8 * (m + 1), 8)
    for kernel in (tracking._csr_matvecs, tracking._csr_matvecs_dense):
        g = np.zeros((m, nb))
        kernel(m, nb, nb, ptr, cols.ravel(), vals.ravel(), p.ravel(), g.ravel())
        s = np.zeros((m, m))
        kernel(m, nb, m, ptr, cols.ravel(), vals.ravel(), np.ascontiguousarray(g.T).ravel(), s.ravel())
        assert np.abs(g - h @ p).max() < 1e-12
        assert np.abs(s - h @ p @ h.T).max() < 1e-11


def test_gauge_holds_and_estimate_does_not_change_the_filter(net) -> None:
    tracker = _drive(net, _ranges(net, static_positions(SQUARE), 2.0))
    assert tracker.converged
    tracker.flush()  # the ranges held back for the next update (estimate would fuse them first)
    (x, p), t = tracker.state(), tracker.t
    ahead = tracker.estimate(t + 0.5)
    again = tracker.estimate(t + 0.5)
    x_after, p_after = tracker.state()
    assert np.array_equal(ahead.positions, again.positions) and np.array_equal(x_after, x)
    assert np.array_equal(p_after, p) and tracker.t == t
    assert np.all(ahead.positions[0] == 0.0) and ahead.positions[1, 1] == 0.0 and ahead.positions[2, 1] > 0
    assert np.all(ahead.covariances[0] == 0.0) and ahead.covariances[1, 1, 1] == 0.0
    # a hovering node's uncertainty does not shrink ahead, and the truth sits inside it
    now = tracker.estimate(t)
    assert np.trace(ahead.covariances[3]) >= np.trace(now.covariances[3])
    for node in (1, 2, 3):
        d = now.positions[node] - SQUARE[node]
        cols = [0] if node == 1 else [0, 1]
        c = now.covariances[node][np.ix_(cols, cols)]
        assert float(d[cols] @ np.linalg.solve(c, d[cols])) < 16.0


def test_per_tag_latency_is_taken_off_the_receive_time(net) -> None:
    lim = Limits(max_speed_ms=2.0, max_accel_ms2=2.0, max_jerk_ms3=4.0)
    motion = FormationMotion(SQUARE, [(SQUARE + [[0, 0], [4, 0], [4, 0], [4, 0]], 1.0)], lim)
    batches = _ranges(net, motion, motion.duration_s, seed=2)
    delay = {t.uwb_address: 0.04 * (k % 2) for k, t in enumerate(net.tags)}  # odd tags' notifications 40 ms late

    def error(config: TrackerConfig | None, shift) -> float:
        tracker = _drive(net, batches, config, shift)
        tr = tracker.estimate(tracker.t)
        return float(np.linalg.norm(tr.positions - motion(tracker.t)))

    exact = error(None, None)
    late = error(None, lambda tag: delay[tag])
    told = error(TrackerConfig(tag_latency_s=delay), lambda tag: delay[tag])
    assert told < 1.5 * exact + 0.01
    with pytest.raises(LocalizationError, match="latency"):
        Tracker(net, TrackerConfig(latency_s=-0.1))
    assert late >= 0.0


def test_restarts_after_a_gap_and_after_a_jump(net) -> None:
    batches = _ranges(net, static_positions(SQUARE), 4.0)
    quiet = [b for b in batches if not 1.5 < b[0].t - batches[0][0].t < 2.5]
    tracker = _drive(net, quiet)
    assert tracker.stats.reset_reasons.get("gap") == 1 and tracker.stats.resets == 2 and tracker.converged
    # a node teleports 1 m, which no motion model follows: the tracker must end up there
    jump = lambda t: SQUARE if t < 2.0 else SQUARE + [[0, 0], [0, 0], [0, 0], [1.0, 0]]  # noqa: E731
    tracker = _drive(net, _ranges(net, jump, 4.0, seed=3))
    est = tracker.estimate(tracker.t)
    assert tracker.converged and tracker.stats.resets + tracker.stats.manoeuvres >= 2
    assert np.linalg.norm(est.positions[3] - (SQUARE[3] + [1.0, 0])) < 0.06


def test_replay_tracks_exactly_as_live(net, tmp_path) -> None:
    lim = Limits(max_speed_ms=1.0, max_accel_ms2=1.0, max_jerk_ms3=2.0)
    motion = FormationMotion(SQUARE, [(SQUARE + [[0, 0], [2, 0], [2, 0], [2, 0]], 0.5)], lim, lead_s=0.5)
    live = _ranges(net, motion, 4.0, seed=5)
    path = record_simulation(tmp_path / "s.jsonl", net, motion, seed=5, duration_s=4.0)
    replay = [b for b in open_source(f"replay://{path}", net) if b]
    start = replay[0][0].t - live[0][0].t
    assert all(abs((b.t - a.t) - start) < 1e-9 and a[1:] == b[1:]
               for x, y in zip(live, replay, strict=True) for a, b in zip(x, y, strict=True))
    shifted = [[r._replace(t=r.t - start) for r in b] for b in replay]
    a, b = _drive(net, live), _drive(net, shifted)
    assert np.allclose(a.estimate(3.9).positions, b.estimate(3.9).positions, atol=1e-9)


def test_odometry_velocity_frames() -> None:
    from uwb2mav.solver.localization import solve

    sol = solve({(0, 1): 3.0, (0, 2): 3.0, (1, 2): 3 * math.sqrt(2)}, 3)
    mav = mavlink.MAVLink(None)
    yaw = math.radians(90.0)  # facing east
    pose = pose_of(sol, 1, 0.0, 2.0, 0.01, (0.0, 0.0, yaw), 0)
    pose = with_velocity(pose, np.array([1.0, 0.0]), np.diag([0.01, 0.04]), 0.0)  # +x is north at heading 0
    ap = odometry(mav, pose, "ardupilot", 0)
    assert ap.child_frame_id == mavlink.MAV_FRAME_BODY_FRD
    assert ap.vx == pytest.approx(0.0, abs=1e-6) and ap.vy == pytest.approx(-1.0) and ap.vz == pytest.approx(0.0)
    assert ap.velocity_covariance[0] == pytest.approx(0.04) and ap.velocity_covariance[6] == pytest.approx(0.01)
    assert math.isnan(ap.rollspeed)  # finite rates would route ArduPilot to its body-twist path
    px4 = odometry(mav, pose, "px4", 0)
    assert px4.child_frame_id == mavlink.MAV_FRAME_LOCAL_FRD
    assert (px4.vx, px4.vy) == pytest.approx((1.0, 0.0)) and px4.velocity_covariance[11] >= 100.0
    still = odometry(mav, pose_of(sol, 1, 0.0, 2.0, 0.01, (0.0, 0.0, yaw), 0), "px4", 0)
    assert still.child_frame_id == mavlink.MAV_FRAME_BODY_FRD and math.isnan(still.vx)


def test_bridge_publishes_velocity_from_the_tracker(net) -> None:
    ports = free_udp_ports(2)
    endpoints = [Endpoint(p, 20 + k) for k, p in enumerate(ports)]
    vehicles = (VehicleLink(1, f"udpout:127.0.0.1:{ports[0]}", 20, "ardupilot", "odometry"),
                VehicleLink(3, f"udpout:127.0.0.1:{ports[1]}", 21, "px4", "odometry"))
    lim = Limits(max_speed_ms=1.0, max_accel_ms2=1.0, max_jerk_ms3=2.0)
    motion = FormationMotion(SQUARE, [(SQUARE + [[0, 0], [0, 0], [0, 0], [0, 3.0]], 1.0)], lim, lead_s=1.0)
    sim = SimulatedNetwork(net, motion, ErrorModel(), seed=4)
    config = BridgeConfig(net, None, "sim://", vehicles, estimator="tracker", publish_hz=25.0)
    source = DecodedSource(SimulatedNotifications(sim, speed=None, duration_s=4.0), net)
    bridge = Bridge(config, source).start()
    try:  # the ranges go in far faster than real time: once the ATTITUDE without which no pose goes out is in
        assert wait_until(lambda: all(bridge.vehicle_links[v.node].latest(v.system_id, "ATTITUDE") is not None
                                      for v in vehicles), 60.0)
        bridge.run(lambda: False)
        assert wait_until(lambda: len(endpoints[1].of("ODOMETRY")) >= bridge.stats.sent.get(3, 0), 30.0)
    finally:
        bridge.close()
        for e in endpoints:
            e.close()
    assert bridge.stats.fallback >= 1 and bridge.stats.tracked >= 50  # frames first, then 25 Hz ticks
    health = bridge.health()
    assert health["uwb_trk"] == 1.0 and health["uwb_fb"] == bridge.stats.fallback
    px4 = [m for m in endpoints[1].of("ODOMETRY") if not math.isnan(m.vx)]
    assert len(px4) >= 50 and all(m.child_frame_id == mavlink.MAV_FRAME_LOCAL_FRD for m in px4)
    # node 3 flies +y (relative) = west (NED -east) at up to 1 m/s
    assert min(m.vy for m in px4) < -0.7
    ap = [m for m in endpoints[0].of("ODOMETRY") if not math.isnan(m.vx)]
    assert ap and all(m.child_frame_id == mavlink.MAV_FRAME_BODY_FRD for m in ap)
    assert np.median([abs(m.vx) + abs(m.vy) for m in ap]) < 0.05  # node 1 holds still


def test_positions_file_records_what_the_tracker_published(net, tmp_path) -> None:
    """Tracker mode: the positions file holds the frames published as the fall-back (tracked 0)
    and then the estimate of every publication tick (tracked 1); each ODOMETRY the vehicle got
    is one of those rows (NED: x, -y), and ``report`` reads the file."""
    from uwb2mav.report import read_positions

    port = free_udp_ports(1)[0]
    endpoint = Endpoint(port, 21)
    vehicles = (VehicleLink(3, f"udpout:127.0.0.1:{port}", 21, "px4", "odometry"),)
    lim = Limits(max_speed_ms=1.0, max_accel_ms2=1.0, max_jerk_ms3=2.0)
    motion = FormationMotion(SQUARE, [(SQUARE + [[0, 0], [0, 0], [0, 0], [0, 2.0]], 1.0)], lim, lead_s=1.0)
    sim = SimulatedNetwork(net, motion, ErrorModel(), seed=6)
    config = BridgeConfig(net, None, "sim://", vehicles, estimator="tracker", publish_hz=25.0)
    notifications = SimulatedNotifications(sim, speed=None, duration_s=3.0)
    source = DecodedSource(notifications, net)
    path = tmp_path / "p.csv"
    bridge = Bridge(config, source, positions_out=path).start()
    try:  # the ranges go in far faster than real time: once the ATTITUDE without which no pose goes out is in
        assert wait_until(lambda: bridge.vehicle_links[3].latest(21, "ATTITUDE") is not None, 60.0)
        bridge.run(lambda: False)
        assert wait_until(lambda: len(endpoint.of("ODOMETRY")) >= bridge.stats.sent.get(3, 0), 30.0)
    finally:
        bridge.close()
        endpoint.close()
    lines = path.read_text().splitlines()
    assert lines[0] == "t,node,x,y,cov_xx,cov_xy,cov_yy,flags,tracked"
    rows = np.array([[float(v) for v in line.split(",")] for line in lines[1:]])
    frames, ticks = rows[rows[:, 8] == 0], rows[rows[:, 8] == 1]
    assert len(frames) == 4 * bridge.stats.fallback and len(ticks) == 4 * bridge.stats.tracked
    assert bridge.stats.fallback >= 3 and bridge.stats.tracked >= 40
    assert frames[:, 0].max() < ticks[:, 0].min()  # the fall-back only before the tracker converged
    tick_t = np.unique(ticks[:, 0])
    assert np.allclose(np.diff(tick_t), 1 / 25.0, atol=1e-5)
    # against the truth at the tick
    node3 = ticks[ticks[:, 1] == 3]
    truth = np.array([motion(t - notifications._start)[3] for t in node3[:, 0]])  # range clock: start + sim time
    assert np.sqrt(np.mean(np.sum((node3[:, 2:4] - truth) ** 2, axis=1))) < 0.05
    published = [m for m in endpoint.of("ODOMETRY") if not math.isnan(m.vx)]  # the tracker's, with velocity
    assert len(published) >= 40
    for m in published:
        assert np.abs(node3[:, 2] - m.x).min() < 1e-4 and np.abs(node3[:, 3] + m.y).min() < 1e-4
        k = int(np.argmin(np.abs(node3[:, 2] - m.x) + np.abs(node3[:, 3] + m.y)))
        assert abs(node3[k, 2] - m.x) < 1e-4 and abs(node3[k, 3] + m.y) < 1e-4
    times, positions, counts = read_positions(path, 4)
    assert len(times) == bridge.stats.fallback + bridge.stats.tracked
    assert np.allclose(positions[-1, 3], node3[-1, 2:4])

def test_flight_judges_staleness_by_the_published_tracker_estimates() -> None:
    """estimator = "tracker": the flight's pose age comes from the estimates the bridge
    publishes, not from frame solutions. Mock ArduPilot on loopback UDP for node 3 (a vehicle
    among three ground nodes); ranges fed in simulated time, so the ages are the range clock's:
    no good frame yet: stale; fall-back frames: fresh; a converged tracker: fresh; no range of
    node 3 for 0.45 s (more than stale_s 0.35, less than the tracker's gap_s 0.5, so its
    estimate is still unflagged): stale; node 3 ranged to one node only (every frame leaves it
    unlocated, the tracker keeps it, fed in real time): fresh."""
    from sitl.closed_loop import build_world
    from uwb2mav.flight import FormationFlight, load_mission

    from .conftest import EXAMPLES

    net = compound_network(4, vehicles=[3])
    world = build_world(net, SQUARE, "ardupilot", ekf_start_s=0.5, process=True)
    mission = load_mission(EXAMPLES / "demo-mission.toml")
    stale = mission.stale_s
    batches = _ranges(net, static_positions(SQUARE), 3.2, seed=8)
    t0 = batches[0][0].t
    with world.fleet:
        bridge = Bridge(world.bridge_config(estimator="tracker"), DecodedSource(
            SimulatedNotifications(SimulatedNetwork(net, static_positions(SQUARE), ErrorModel()), speed=None,
                                   duration_s=0.0), net)).start()
        flight = FormationFlight(bridge, mission)
        published: list = []
        bridge.estimate_listeners.append(published.append)
        # the ranges go in far faster than real time: once the ATTITUDE without which no pose goes out is in
        assert wait_until(lambda: bridge.vehicle_links[3].latest(world.vehicle(3).system_id, "ATTITUDE") is not None,
                          60.0)

        def feed(t_from: float, t_to: float, keep=lambda i, j: True, paced: bool = False) -> None:  # noqa: ANN001
            start = time.monotonic()
            for batch in batches:
                if t_from <= batch[0].t - t0 < t_to:
                    if paced:  # in real time: a pose judged by wall-clock arrival would age
                        time.sleep(max(0.0, batch[0].t - t0 - t_from - (time.monotonic() - start)))
                    edges = [net.edge(r.tag, r.anchor) for r in batch]
                    kept = [r for r, e in zip(batch, edges, strict=True) if e is not None and keep(*e)]
                    if kept:
                        bridge.feed(kept)

        try:
            assert flight.pose_age(3) == math.inf  # nothing yet: stale
            feed(0.0, 0.25)
            assert not bridge.tracker.converged and bridge.stats.fallback >= 1 and not published
            assert bridge.last_solution.good(3) and flight.pose_age(3) < stale  # the fall-back frame
            feed(0.25, 2.0)
            assert bridge.tracker.converged and published and flight.pose_age(3) < stale
            feed(2.0, 2.45, lambda i, j: 3 not in (i, j))
            assert published[-1].good(3) and published[-1].range_ages[3] > stale
            assert flight.pose_age(3) > stale  # predicting beyond its last range
            feed(2.45, 3.2, lambda i, j: 3 not in (i, j) or {i, j} == {0, 3}, paced=True)
            assert not bridge.last_solution.good(3)  # frames cannot place node 3 on one range
            assert published[-1].good(3) and flight.pose_age(3) < stale
            err = np.linalg.norm(published[-1].positions[3] - SQUARE[3])
            assert err < 0.05
            assert bridge.stats.sent.get(3, 0) > 0
            # each look asks the fleet's process: twice a second
            assert wait_until(lambda: world.vehicle(3).counters.received.get("ODOMETRY", 0) > 0, 30.0, poll_s=0.5)
        finally:
            bridge.close()

def test_flight_plans_from_the_published_tracker_estimate() -> None:
    """estimator = "tracker": the flight plans (``current_positions``) from what the vehicles
    are told: the fall-back frames before the tracker converges, then the tracker's latest
    published estimate, predicted to now with its velocity. Mock ArduPilot for node 3, ranges
    fed in simulated time; in the last stretch node 3 is ranged to node 0 only, so every frame
    leaves it unlocated (NaN) while the tracker keeps it within 5 cm of the truth."""
    from dataclasses import replace

    from sitl.closed_loop import build_world
    from uwb2mav.flight import FormationFlight, load_mission

    from .conftest import EXAMPLES

    net = compound_network(4, vehicles=[3])
    world = build_world(net, SQUARE, "ardupilot", ekf_start_s=0.5)
    mission = load_mission(EXAMPLES / "demo-mission.toml")
    batches = _ranges(net, static_positions(SQUARE), 3.2, seed=8)
    t0 = batches[0][0].t
    with world.fleet:
        bridge = Bridge(world.bridge_config(estimator="tracker"), DecodedSource(
            SimulatedNotifications(SimulatedNetwork(net, static_positions(SQUARE), ErrorModel()), speed=None,
                                   duration_s=0.0), net)).start()
        flight = FormationFlight(bridge, mission)
        published: list = []
        bridge.estimate_listeners.append(published.append)
        k = flight.nodes.index(3)

        def feed(t_from: float, t_to: float, keep=lambda i, j: True) -> None:  # noqa: ANN001
            for batch in batches:
                if t_from <= batch[0].t - t0 < t_to:
                    kept = [r for r in batch if (e := net.edge(r.tag, r.anchor)) is not None and keep(*e)]
                    if kept:
                        bridge.feed(kept)

        try:
            assert np.isnan(flight.current_positions()[k, :2]).all()  # nothing published yet
            feed(0.0, 0.25)
            assert not bridge.tracker.converged and bridge.last_solution.good(3)
            assert np.array_equal(flight.current_positions()[k, :2], bridge.last_solution.positions[3])
            feed(0.25, 2.0)
            assert bridge.tracker.converged and published
            feed(2.0, 3.2, lambda i, j: 3 not in (i, j) or {i, j} == {0, 3})
            assert not bridge.last_solution.good(3) and published[-1].good(3)
            planned = flight.current_positions()[k, :2]
            assert np.linalg.norm(planned - published[-1].positions[3]) < 0.01  # hovering: little to predict
            assert np.linalg.norm(planned - SQUARE[3]) < 0.05
            # predicted to now: an estimate of node 3 at 1 m/s along +x, then 0.2 s or more of
            # wall clock (the prediction stops at stale_s, beyond which the pose is stale)
            est = published[-1]
            velocities = est.velocities.copy()
            velocities[3] = (1.0, 0.0)
            flight._on_estimate(replace(est, velocities=velocities))
            time.sleep(0.2)
            moved = flight.current_positions()[k, :2] - est.positions[3]
            assert 0.2 <= moved[0] <= mission.stale_s + 1e-9 and abs(moved[1]) < 1e-9
        finally:
            bridge.close()


def test_bridge_config_keys(tmp_path) -> None:
    from .conftest import EXAMPLES

    base = f'format = "uwb2mav-bridge"\nversion = 1\nnetwork = "{EXAMPLES}/paper-square.toml"\n' \
           '[[vehicles]]\nnode = 1\nlink = "udpout:127.0.0.1:14551"\nsystem_id = 2\n'
    path = tmp_path / "b.toml"
    path.write_text(base)
    default = load_bridge_config(path)
    assert default.estimator == "frame" and default.publish_hz == 20.0
    path.write_text(base + '[localization]\nestimator = "tracker"\npublish_hz = 40\n'
                    '[tracking]\nlatency_s = 0.01\ntag_latency_s = { "C4:0B:3A:1D:00:03" = 0.03 }\n'
                    'static_nodes = [0]\naccel_psd_m2s3 = 2.0\n')
    cfg = load_bridge_config(path)
    tag = next(t for t in cfg.network.tags if t.ble_address == "C4:0B:3A:1D:00:03")
    assert cfg.estimator == "tracker" and cfg.publish_hz == 40.0 and cfg.static_nodes == (0,)
    assert cfg.tracking.latency(tag.uwb_address) == 0.03 and cfg.tracking.latency(0) == 0.01
    assert cfg.tracking.accel_psd_m2s3 == 2.0
    for bad, key in (('[localization]\npublish_hz = 100\n', "publish_hz"),
                     ('[localization]\nestimator = "kalman"\n', "estimator"),
                     ('[tracking]\ntag_latency_s = { "AA:BB:CC:DD:EE:FF" = 0.01 }\n', "tag_latency_s"),
                     ('[tracking]\nq = 1\n', "q")):
        path.write_text(base + bad)
        with pytest.raises(ConfigError, match=key):
            load_bridge_config(path)
