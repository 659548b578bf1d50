"""Slant ranges to horizontal distances with node heights (uwb2mav.solver.heights)."""

from __future__ import annotations

import dataclasses
import math
import time

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from uwb2mav.errors import LocalizationError
from uwb2mav.solver.flags import NodeFlag
from uwb2mav.solver.heights import HorizontalReducer, horizontal_ranges, horizontal_sigma
from uwb2mav.solver.localization import solve

from .conftest import EXAMPLES, wait_until


def _slants(xyz: np.ndarray) -> dict[tuple[int, int], float]:
    n = len(xyz)
    return {(i, j): float(np.linalg.norm(xyz[i] - xyz[j])) for i in range(n) for j in range(i + 1, n)}


def test_exact_slants_reduce_to_the_true_horizontal_distances() -> None:
    rng = np.random.default_rng(4)
    xyz = np.c_[rng.uniform(0, 10, (6, 2)), [0.0, 0.0, 1.2, 2.5, 4.0, 5.0]]
    out = horizontal_ranges(_slants(xyz), list(xyz[:, 2]), [0.05] * 6, 0.03)
    assert out.inconsistent == ()
    for (i, j), h in out.ranges.items():
        assert h == pytest.approx(float(np.linalg.norm(xyz[i, :2] - xyz[j, :2])), abs=1e-12)


def test_one_height_leaves_ranges_and_sigmas_alone() -> None:
    ranges = {(0, 1): 3.0, (0, 2): 4.0, (1, 2): 5.0}
    out = horizontal_ranges(ranges, [1.5, 1.5, 1.5], [0.1, 0.1, 0.1], {(0, 1): 0.02, (0, 2): 0.03, (1, 2): 0.04})
    assert out.ranges == pytest.approx(ranges)
    assert out.sigmas == pytest.approx({(0, 1): 0.02, (0, 2): 0.03, (1, 2): 0.04})
    assert out.sigma_array() == pytest.approx([0.02, 0.03, 0.04])


@pytest.mark.parametrize("h, dz, sigma, s_i, s_j", [(6.0, 2.0, 0.03, 0.05, 0.0), (3.0, 4.0, 0.03, 0.1, 0.02),
                                                     (8.0, 0.5, 0.05, 0.2, 0.2)])
def test_propagated_sigma_matches_monte_carlo(h: float, dz: float, sigma: float, s_i: float, s_j: float) -> None:
    """The first-order sigma against the spread of sqrt(s^2 - dz^2) over noisy ranges and heights."""
    rng = np.random.default_rng(11)
    n = 200_000
    slant = math.hypot(h, dz) + sigma * rng.standard_normal(n)
    dz_noisy = dz + s_i * rng.standard_normal(n) - s_j * rng.standard_normal(n)
    spread = float(np.std(np.sqrt(slant**2 - dz_noisy**2)))
    predicted = horizontal_sigma(math.hypot(h, dz), dz, sigma, s_i**2 + s_j**2)
    assert predicted == pytest.approx(spread, rel=0.03)
    assert predicted > sigma  # a height difference only ever adds uncertainty


def test_sigma_stays_finite_where_the_horizontal_distance_vanishes() -> None:
    # a vehicle right above a ground module: h -> 0, where the first-order form diverges
    for h in (0.0, 1e-6, 0.01):
        s = horizontal_sigma(math.hypot(h, 3.0), 3.0, 0.03, 0.1**2)
        v = math.hypot(h, 3.0) ** 2 * 0.03**2 + 9.0 * 0.1**2
        assert math.isfinite(s) and s <= v**0.25 + 1e-12


def test_a_range_shorter_than_the_height_difference_is_an_inconsistent_edge() -> None:
    ranges = {(0, 1): 1.0, (0, 2): 5.0, (1, 2): float("nan"), (1, 3): 2.0}
    out = horizontal_ranges(ranges, [0.0, 3.0, 0.0, 3.0], [0.0, 0.1, 0.0, 0.1], 0.03)
    assert out.inconsistent == ((0, 1), (1, 2))
    assert set(out.ranges) == {(0, 2), (1, 3)}
    assert all(math.isfinite(v) for v in [*out.ranges.values(), *out.sigmas.values()])


def test_a_value_that_is_not_a_range_reaches_the_solver_and_is_refused_there() -> None:
    # 0 mm between nodes with uncertain heights once divided 0 by 0 here, before the solver's door
    heights, height_sigmas = [0.0, 0.0, 2.0, 0.0], [0.1, 0.1, 0.1, 0.1]
    ranges = {(0, 1): 0.0, (0, 2): -1.0, (0, 3): math.inf, (1, 2): 3.5, (1, 3): 3.0, (2, 3): 4.0}
    for out in (horizontal_ranges(ranges, heights, height_sigmas, 0.03),
                HorizontalReducer()(ranges, heights, height_sigmas, 0.03)):
        assert out.inconsistent == ()
        assert [out.ranges[e] for e in ((0, 1), (0, 2), (0, 3))] == [0.0, -1.0, math.inf]
        assert all(out.sigmas[e] == 0.03 for e in ((0, 1), (0, 2), (0, 3)))
        sol = solve(out.ranges, 4, sigma=out.sigma_array())
        assert set(sol.refused) == {(0, 1), (0, 2), (0, 3)}
    assert horizontal_sigma(0.0, 0.0, 0.03, 0.02) == 0.03


def test_a_climbing_node_is_reduced_with_its_height_at_each_range_time() -> None:
    """Heights given at one time, node 1 climbing at 1 m/s: a range 0.5 s old was measured 0.5 m
    lower. Slants of the true layout then reduce to the true horizontal distances."""
    # at the heights' time node 1 is at 3.0 m; edge (0, 1) was ranged at 2.5 m, edge (1, 2) at 2.9 m
    ranges = {(0, 1): math.hypot(4.0, 2.5), (1, 2): math.hypot(2.0, 2.9 - 0.5), (0, 2): math.hypot(3.0, 0.5)}
    heights, rates, ages = [0.0, 3.0, 0.5], [0.0, 1.0, 0.0], {(0, 1): 0.5, (1, 2): 0.1}
    out = horizontal_ranges(ranges, heights, [0.0, 0.01, 0.0], 0.03, rates, ages)
    assert out.ranges == pytest.approx({(0, 1): 4.0, (1, 2): 2.0, (0, 2): 3.0}, abs=1e-12)
    assert out.sigmas[(0, 1)] == pytest.approx(horizontal_sigma(ranges[(0, 1)], -2.5, 0.03, 0.01**2))
    stale = horizontal_ranges(ranges, heights, [0.0, 0.01, 0.0], 0.03)  # the heights' time for every range
    assert stale.ranges[(0, 1)] == pytest.approx(math.sqrt(4.0**2 + 2.5**2 - 3.0**2))  # 3.64 m, 36 cm short
    assert stale.ranges[(0, 2)] == pytest.approx(3.0)
    with pytest.raises(LocalizationError, match="climb_rates: one per node"):
        horizontal_ranges(ranges, heights, [0.0] * 3, 0.03, [1.0], ages)


def test_bridge_reduces_with_the_height_at_each_range_time_and_the_pairs_that_ranged(tmp_path) -> None:  # noqa: ANN001
    """A vehicle climbing at 1 m/s (LOCAL_POSITION_NED z = -3, vz = -1): a range measured 0.5 s
    before now is reduced with its height then; an edge ranged from one end only (a PANS tag
    ranges at most four anchors) keeps one range's sigma, one ranged from both ends gets 1/sqrt(2)."""
    from sitl.networks import compound_network
    from sitl.vehicle import free_udp_ports
    from uwb2mav.bridge import Bridge
    from uwb2mav.bridge_config import BridgeConfig, VehicleLink
    from uwb2mav.io.sources import open_source
    from uwb2mav.mavlink.mav import mavutil
    from uwb2mav.solver.assembler import Frame

    net = compound_network(3, vehicles={2})
    (port,) = free_udp_ports(1)
    config = BridgeConfig(net, None, "csv://", (VehicleLink(2, f"udpout:127.0.0.1:{port}", 3, "ardupilot", "odometry",
                                                            height_sigma_m=0.05),))
    fc = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=3, source_component=1)
    empty = tmp_path / "none.csv"
    empty.write_text("t,tag,anchor,distance_m,quality\n")
    bridge = Bridge(config, open_source(f"csv://{empty}", net)).start()
    latest = bridge.vehicle_links[2].latest
    try:
        deadline = time.monotonic() + 60.0
        while 2 not in bridge.node_heights()[2]:
            assert time.monotonic() < deadline, "no live height"
            fc.recv_match(blocking=True, timeout=0.1)  # learns the bridge's address from its heartbeat
            fc.mav.local_position_ned_send(0, 1.0, 2.0, -3.0, 0.0, 0.0, -1.0)
        tag, anchor = {d.node: d.uwb_address for d in net.tags}, {d.node: d.uwb_address for d in net.anchors}
        while True:
            # the expected height is worked out on the test's clock, the bridge's on its own a moment
            # later: at 1 m/s every millisecond between is a millimetre, and the carry stops at
            # LIVE_HEIGHT_CARRY_S. Judged only when the LOCAL_POSITION_NED is fresh and the whole
            # look took under 3 ms (within 2 mm of horizontal distance); a loaded machine's pause
            # in between makes a new look, never a wider tolerance
            assert time.monotonic() < deadline, "no look without a pause"
            sent = time.time()
            fc.mav.local_position_ned_send(0, 1.0, 2.0, -3.0, 0.0, 0.0, -1.0)
            assert wait_until(lambda sent=sent: latest(3, "LOCAL_POSITION_NED")._timestamp >= sent - 0.001, 30.0)
            lpn = latest(3, "LOCAL_POSITION_NED")
            m0, w0 = time.monotonic(), time.time()
            up = 3.0 + (w0 - lpn._timestamp) - 0.5  # where it was 0.5 s ago
            slant = {(0, 1): 5.0, (0, 2): math.hypot(4.0, up)}
            frame = Frame(m0, 0, {(tag[0], anchor[1]): 5.0, (tag[1], anchor[0]): 5.0,
                                  (tag[2], anchor[0]): slant[(0, 2)]},
                          {(tag[0], anchor[1]): 0.0, (tag[1], anchor[0]): 0.0, (tag[2], anchor[0]): 0.5})
            flat = bridge.horizontal(slant, frame)
            now = bridge.horizontal(slant)  # without the frame: the height now
            if time.monotonic() - m0 < 0.003 and w0 - lpn._timestamp < 0.1:
                break
        assert flat.ranges[(0, 2)] == pytest.approx(4.0, abs=0.005)
        assert flat.sigmas[(0, 1)] == pytest.approx(0.03 / math.sqrt(2))
        assert flat.sigmas[(0, 2)] == pytest.approx(horizontal_sigma(slant[(0, 2)], up, 0.03, 0.05**2 + 0.02**2),
                                                    rel=1e-3)
        assert now.ranges[(0, 2)] < 3.8  # 0.5 m higher
    finally:
        bridge.close()
        fc.close()


def test_bad_inputs_raise_project_errors() -> None:
    with pytest.raises(LocalizationError, match="one per node"):
        horizontal_ranges({(0, 1): 2.0}, [0.0, 1.0], [0.1], 0.03)
    with pytest.raises(LocalizationError, match="outside 0..1"):
        horizontal_ranges({(0, 2): 2.0}, [0.0, 1.0], [0.1, 0.1], 0.03)


# --- closed loop: ground modules at 0 m, vehicles hovering and climbing --------------------------

GROUND_AND_VEHICLES_XY = np.array([[0.0, 0.0], [7.0, 0.0], [1.0, 6.0], [5.5, 4.5], [3.0, 2.0]])
"""Nodes 0-2 ground modules (the gauge), 3 and 4 vehicles; metres, relative frame (the offline test)."""
CLOSED_LOOP_XY = np.array([[0.0, 0.0], [7.0, 0.0], [1.0, 6.0], [5.5, 4.5], [3.0, 2.0], [4.5, 1.0], [2.0, 4.0],
                           [6.0, 2.5]])
"""Nodes 0-2 ground modules at 0 m (the gauge); 3-7 vehicles; metres, relative frame."""
HOVER_M = {3: 5.0, 5: 1.0}
"""The static vehicles' heights, metres above the ground modules."""
CLIMBERS = (4, 6, 7)
"""Vehicles that climb from the ground at CLIMB_MS to CLIMB_TOP_M, then descend at CLIMB_MS."""
CLIMB_MS, CLIMB_TOP_M, CLIMB_BOTTOM_M = 1.0, 5.0, 0.5
HEIGHT_SIGMA_M = 0.01
"""The vehicles' live-height standard deviation given to the bridge. The mock autopilot reports
its true height (a perfect barometer) with vz; a climber's is then off by what the bridge's
carrying of it to each range's time misses."""


def horizontal_bound(xyz: np.ndarray, network, sigma: float, height_sigmas: list[float],  # noqa: ANN001
                     counts: dict[tuple[int, int], int] | None = None) -> np.ndarray:
    """The CRLB of the horizontal solve at the true 3-D layout, each edge's sigma reduced to
    horizontal with the true height difference and the heights' standard deviations. ``counts``:
    how many tag-anchor pairs really range each node pair (default: the network's every pair)."""
    from uwb2mav.solver.localization import crlb

    counts = counts or network.edge_counts()
    edges = sorted(counts)
    sigmas = []
    for i, j in edges:
        dz = xyz[i, 2] - xyz[j, 2]
        sigmas.append(horizontal_sigma(float(np.linalg.norm(xyz[i] - xyz[j])), dz, sigma / math.sqrt(counts[(i, j)]),
                                       height_sigmas[i] ** 2 + height_sigmas[j] ** 2))
    return crlb(xyz[:, :2], edges, sigmas)


def frame_pairs(frame, network) -> dict[tuple[int, int], int]:  # noqa: ANN001
    """Per node pair, how many tag-anchor pairs ranged it in ``frame`` (the bound of that frame:
    on a loaded machine some ranges arrive too late for their frame)."""
    counts: dict[tuple[int, int], int] = {}
    for tag, anchor in frame.ranges:
        e = network.edge(tag, anchor)
        if e is not None:
            counts[e] = counts.get(e, 0) + 1
    return counts


def ranged_pairs(notifications) -> dict[tuple[int, int], int]:  # noqa: ANN001
    """Per node pair, how many tag-anchor pairs the simulated network ranges (a PANS tag ranges
    to at most four anchors)."""
    counts: dict[tuple[int, int], int] = {}
    for tag in notifications.sim.tags.values():
        for anchor in tag.anchors:
            e = (min(tag.device.node, anchor.node), max(tag.device.node, anchor.node))
            counts[e] = counts.get(e, 0) + 1
    return counts


def test_closed_loop_heights_from_local_position_ned() -> None:
    """Vehicles 3 and 5 hover at 5 m and 1 m; vehicles 4, 6 and 7 climb from the ground at 1 m/s
    to 5 m and come down at 1 m/s; the bridge takes their heights from LOCAL_POSITION_NED while
    they fly on its poses. Horizontal RMSE against the CRLB (all nodes, the vehicles, the
    climbers while climbing), no gross error unflagged; the same slant ranges solved as if
    horizontal are far off. The autopilots run in a child process and fly the climb on their own
    clock once the bridge's poses arrive; the run lasts until the climbers are down (not a fixed
    window); the checks' own solves wait until it is over, so a loaded machine does not make the
    bridge fall behind its frames."""
    from sitl.closed_loop import build_world
    from sitl.fleet_process import ClimbAndDescend
    from sitl.networks import compound_network
    from uwb2mav.bridge import Bridge
    from uwb2mav.io.sources import DecodedSource
    from uwb2mav.network import load_network_dict
    from uwb2mav.solver.localization import solve

    vehicles = (3, 4, 5, 6, 7)
    data = compound_network(8, vehicles=set(vehicles)).to_dict()
    for node in data["nodes"][:3]:
        node.update(height_m=0.0, height_sigma_m=0.0)  # ground modules, exactly at 0 m in the simulation
    net = load_network_dict(data)
    world = build_world(net, CLOSED_LOOP_XY, flavour="px4", process=True)  # the autopilots on their own processor
    for node, up in HOVER_M.items():
        v = world.vehicle(node)
        at = v.true_pos * [1.0, 1.0, 0.0] - [0.0, 0.0, up]
        v.update(true_pos=at, armed=True, target_pos=at.copy())
    climbers = {node: world.vehicle(node) for node in CLIMBERS}
    for v in climbers.values():  # flown on the vehicle's own clock, in the fleet's process, once poses arrive
        world.fleet.programs[v.system_id] = ClimbAndDescend(CLIMB_MS, CLIMB_TOP_M, CLIMB_BOTTOM_M,
                                                            start_after_poses=1)
    config = world.bridge_config(profile="px4")
    config = dataclasses.replace(config, vehicles=tuple(dataclasses.replace(v, height_sigma_m=HEIGHT_SIGMA_M)
                                                        for v in config.vehicles))
    height_sigmas = [*net.height_sigmas()[:3], *[HEIGHT_SIGMA_M] * len(vehicles)]
    rows = []
    with world.fleet:
        notifications = world.simulated_notifications(seed=5)
        counts = ranged_pairs(notifications)
        assert sorted(set(counts.values())) == [1, 2]  # a tag ranges four anchors: some pairs only from one end
        bridge = Bridge(config, DecodedSource(notifications, net)).start()

        def sample(frame, sol) -> None:  # noqa: ANN001
            # in the bridge's thread: record only; the checks' own solves wait until the run is over
            truth, used = world.true_positions(), bridge.node_heights()[0]
            fleet_t, stepped, _, _ = climbers[CLIMBERS[0]].kinematics()
            for k, up in enumerate(truth[list(CLIMBERS), 2]):
                topped[k] |= up > CLIMB_TOP_M - 0.1
                if topped[k] and up < CLIMB_BOTTOM_M + 0.05 and k not in landed:
                    landed[k] = stepped  # the wall time it was down
            last["t"] = frame.t
            if frame.index < 5:
                return
            rows.append((truth, sol.positions.copy(), sol.flags.copy(), bridge.assembler.node_ranges(frame, None),
                         frame_pairs(frame, net), used, [climbers[k].true_vel[2] for k in CLIMBERS],
                         max(time.time() - bridge.vehicle_links[k].latest(k + 1, "LOCAL_POSITION_NED")._timestamp
                             for k in vehicles), stepped - fleet_t, time.monotonic() - frame.t))

        topped, landed, last = [False] * len(CLIMBERS), {}, {"t": -math.inf}
        bridge.listeners.append(sample)
        try:  # until the frames reach the climbers' landing (about 12 s), however late a loaded machine gets there
            bridge.run(lambda: len(landed) == len(CLIMBERS) and last["t"] >= max(landed.values()), duration_s=90.0)
        finally:
            bridge.close()
    lag = np.array([r[9] for r in rows])
    print(f"heights closed loop: {len(rows)} frames, handled {np.median(lag):.3f} s (median), "
          f"{lag.max():.3f} s (max) after their time")
    # the fleet's own process keeps its clock with the wall's (slip: its steps' wall time minus
    # its vehicle time); were it starved, its vehicles would stop moving and reporting while the
    # radios range on (a world a real vehicle never makes): frames within a second of a slip, or
    # with telemetry 1.5 periods old, would be left out
    slip = np.array([r[8] for r in rows])
    steady = np.array([abs(slip[k] - slip[max(k - 10, 0)]) < 0.02 for k in range(len(rows))])
    # a frame handled more than staleness_s + period_s after its time is reduced as if just ranged (the
    # bridge's live-clock rule): a starved bridge process, outside what the heights reduction promises
    in_time = lag <= config.staleness_s + config.period_s
    live = (np.array([r[7] for r in rows]) < 0.15) & steady & in_time
    assert live.mean() > 0.7, (live.mean(), "handled in time", in_time.mean())
    rows = [r for r, keep in zip(rows, live, strict=True) if keep]
    bounds = [horizontal_bound(r[0], net, config.sigma_m, height_sigmas, r[4]) for r in rows]
    heights = np.array([r[0][:, 2] for r in rows])
    assert np.allclose(heights[:, :3], 0.0) and np.allclose(heights[:, [3, 5]], [5.0, 1.0], atol=0.05)
    climbs = list(CLIMBERS)
    assert (heights[:, climbs].max(axis=0) > 4.5).all() and (heights[:, climbs].min(axis=0) < 1.0).all()
    rate = np.abs(np.array([r[6] for r in rows]))
    climbing = (np.abs(rate - CLIMB_MS) < 0.05) & (heights[:, climbs] > 0.3)  # (frames, climbers) at 1 m/s
    assert climbing.any(axis=0).all() and climbing.sum() >= 150, climbing.sum(axis=0)
    assert all(bridge.stats.live_heights[k] >= bridge.stats.frames - 5 for k in vehicles)
    used = np.array([r[5] for r in rows])
    assert np.allclose(used[:, :3], 0.0) and np.allclose(used[:, [3, 5]], heights[:, [3, 5]], atol=0.01)
    # the climbers' LOCAL_POSITION_NED carried by its vz: the frozen height of the latest message would be
    # 5 cm behind at the median (a telemetry period at 1 m/s); a late telemetry thread may leave a few behind
    off = np.abs(used[:, climbs] - heights[:, climbs])
    assert np.median(off) < 0.02 and off.max() < 0.3, (np.median(off), off.max())
    err = np.array([np.linalg.norm(r[1] - r[0][:, :2], axis=1) for r in rows])
    flags = np.array([r[2] for r in rows])
    bound = np.array(bounds)
    good = flags == 0
    withheld = {f.name: int(((flags[:, 1:] & f.value) != 0).sum()) for f in NodeFlag if f.value}
    assert good[:, 1:].mean() > 0.9, ("most frames published", good[:, 1:].mean(), withheld,
                                      dict(bridge.stats.stale_heights), "lag s", np.percentile(lag, [50, 90, 100]))
    assert np.isfinite(bound[good]).all()  # nothing published that its frame's ranges cannot place
    gross = good & (err > np.maximum(0.3, 6 * bound))
    assert not gross.any(), err[gross]

    def ratio(nodes: list[int], frames: np.ndarray) -> float:
        frames = np.broadcast_to(frames.reshape(len(rows), -1), (len(rows), len(nodes)))
        g = good[:, nodes] & frames
        return float(np.sqrt(np.sum(np.where(g, err[:, nodes], 0.0) ** 2)
                             / np.sum(np.where(g, bound[:, nodes], 0.0) ** 2)))

    every = np.ones(len(rows), bool)
    others = list(range(1, net.n_nodes))
    print(f"heights closed loop: horizontal RMSE/CRLB {ratio(others, every):.3f} (vehicles "
          f"{ratio(list(vehicles), every):.3f}; climbers at 1 m/s {ratio(climbs, climbing):.3f} over "
          f"{climbing.sum()} node-frames) over {good[:, 1:].sum()} node-frames")
    assert ratio(others, every) <= 1.1
    assert ratio(list(vehicles), every) <= 1.1
    assert ratio(climbs, climbing) <= 1.1  # about 240 node-frames: 0.95-0.98 here
    some = range(0, len(rows), 6)  # the slant ranges solved as if horizontal (a 40 ms solve) in every sixth frame
    flat_err = np.array([np.linalg.norm(solve(rows[k][3], net.n_nodes).positions - rows[k][0][:, :2], axis=1)
                         for k in some])
    flat_ratio = np.sqrt(np.nanmean(flat_err[:, 1:] ** 2) / np.mean(bound[some, 1:] ** 2))
    print(f"heights ignored: horizontal RMSE/CRLB {flat_ratio:.1f} over {len(some)} frames")
    assert flat_ratio > 3.0, flat_ratio  # the test can tell heights from none


def _bridge_config_text(vehicle_keys: str) -> str:
    return (f'format = "uwb2mav-bridge"\nversion = 1\nnetwork = "{EXAMPLES}/rtls-4-anchors.toml"\n'
            f'[[vehicles]]\nnode = 4\nlink = "udpout:127.0.0.1:14551"\n{vehicle_keys}\n'
            '[[vehicles]]\nnode = 5\nlink = "udpout:127.0.0.1:14552"\n')


def test_bridge_config_height_keys(tmp_path) -> None:  # noqa: ANN001
    from uwb2mav.bridge_config import load_bridge_config
    from uwb2mav.errors import ConfigError

    path = tmp_path / "b.toml"
    path.write_text(_bridge_config_text('takeoff_height_m = 0.4\nheight_sigma_m = 0.05'))
    cfg = load_bridge_config(path)
    v4, v5 = cfg.vehicles
    assert (v4.height_source, v4.takeoff_height_m, v4.height_sigma_m) == ("vehicle", 0.4, 0.05)
    assert (v5.height_source, v5.takeoff_height_m, v5.height_sigma_m) == ("vehicle", None, 0.1)
    for keys, key, fragment in [('height_source = "baro"', "vehicles[0].height_source", "vehicle, network"),
                                ('height_source = "network"\ntakeoff_height_m = 1.0', "vehicles[0].takeoff_height_m",
                                 "height_source = 'network'"),
                                ("height_sigma_m = -1.0", "vehicles[0].height_sigma_m", "[0.0, 100.0]"),
                                ('takeoff_height_m = "low"', "vehicles[0].takeoff_height_m", "finite number")]:
        path.write_text(_bridge_config_text(keys))
        with pytest.raises(ConfigError) as info:
            load_bridge_config(path)
        assert str(info.value).startswith(str(path)) and key in str(info.value) and fragment in str(info.value)


def test_bridge_heights_live_from_local_position_ned_plus_takeoff_height(tmp_path) -> None:  # noqa: ANN001
    """A vehicle at LOCAL_POSITION_NED z = -2.5 (2.5 m above where it took off, on a 0.4 m
    stand): its node is at 2.9 m; the other vehicle, silent, stands at its network height;
    when the first one's telemetry goes stale its height is unknown."""
    from sitl.vehicle import free_udp_ports
    from uwb2mav.bridge import LIVE_HEIGHT_TIMEOUT_S, Bridge
    from uwb2mav.bridge_config import load_bridge_config
    from uwb2mav.io.sources import open_source
    from uwb2mav.mavlink.mav import mavutil

    path = tmp_path / "b.toml"
    port, other = free_udp_ports(2)
    path.write_text(_bridge_config_text('takeoff_height_m = 0.4\nheight_sigma_m = 0.05')
                    .replace("14551", str(port)).replace("14552", str(other)))
    cfg = load_bridge_config(path)
    fc = mavutil.mavlink_connection(f"udpin:127.0.0.1:{port}", source_system=5, source_component=1)
    cfg = dataclasses.replace(cfg, vehicles=tuple(dataclasses.replace(v, system_id=5 if v.node == 4 else 6)
                                                  for v in cfg.vehicles))
    empty = tmp_path / "none.csv"
    empty.write_text("t,tag,anchor,distance_m,quality\n")
    bridge = Bridge(cfg, open_source(f"csv://{empty}", cfg.network)).start()
    try:
        deadline = time.monotonic() + 10.0
        live: set[int] = set()
        while time.monotonic() < deadline and 4 not in live:
            fc.recv_match(blocking=True, timeout=0.1)  # learns the bridge's address from its heartbeat
            fc.mav.local_position_ned_send(0, 1.0, 2.0, -2.5, 0.0, 0.0, 0.0)
            heights, sigmas, live = bridge.node_heights()
        assert live == {4}
        assert heights[4] == pytest.approx(2.9) and sigmas[4] == 0.05
        assert heights[5] == pytest.approx(0.15) and heights[:4] == [2.0] * 4
        # telemetry stops: once it is older than the timeout the height is unknown, and the
        # vehicle's ranges leave the frame (it is not located, so its pose is withheld)
        time.sleep(LIVE_HEIGHT_TIMEOUT_S + 0.2)
        heights, _, live = bridge.node_heights()
        assert live == set() and math.isnan(heights[4]) and heights[5] == pytest.approx(0.15)
        flat = bridge.horizontal({(0, 4): 3.0, (1, 4): 4.0, (0, 5): 3.5})
        assert set(flat.ranges) == {(0, 5)} and bridge.stats.stale_heights == {4: 1}
    finally:
        bridge.close()
        fc.close()


def test_simulated_ranges_are_slants_of_static_and_climbing_heights() -> None:
    from sitl.dwm_network import ErrorModel, SimulatedNetwork, climbing
    from sitl.networks import compound_network
    from uwb2mav.ble.decoding import NotificationDecoder
    from uwb2mav.ranges import Notification

    net = compound_network(3)
    xy = np.array([[0.0, 0.0], [4.0, 0.0], [0.0, 3.0]])
    fn = climbing(xy, [0.0, 1.0, 0.0], {2: 1.0}, top_m=5.0, start_s=1.0)
    assert fn(0.5)[2, 2] == 0.0 and fn(3.0)[2, 2] == pytest.approx(2.0) and fn(9.0)[2, 2] == 5.0
    sim = SimulatedNetwork(net, fn, ErrorModel(sigma_m=0.0, quantise=False))
    decoder = NotificationDecoder(net)
    checked = 0
    for t, tag, value in sim.step(8.0):
        truth = fn(t)
        for r in decoder.decode(Notification(t, t, tag, value)):
            i, j = net.edge(r.tag, r.anchor)
            assert r.distance_m == pytest.approx(float(np.linalg.norm(truth[i] - truth[j])), abs=1e-3)
            checked += 1
    assert checked > 200


def test_offline_path_reduces_with_the_network_heights(tmp_path) -> None:  # noqa: ANN001
    """A recording of ground modules at 0 m and modules on masts at 2.1 m and 5 m, solved offline
    with the heights of the network file: horizontal RMSE at the CRLB; without the heights, far off."""
    from sitl.dwm_network import ErrorModel, static_positions
    from sitl.networks import compound_network
    from sitl.scenarios import record_simulation
    from uwb2mav.io.offline import solve_recording
    from uwb2mav.network import load_network_dict

    data = compound_network(5).to_dict()
    heights = [0.0, 0.0, 0.0, 2.1, 5.0]
    for node, h in zip(data["nodes"], heights, strict=True):
        node.update(height_m=h, height_sigma_m=0.0)
    net = load_network_dict(data)
    xyz = np.c_[GROUND_AND_VEHICLES_XY, heights]
    path = record_simulation(tmp_path / "masts.jsonl", net, static_positions(xyz[:, :2], heights),
                             ErrorModel(sigma_m=0.03, quantise=False), seed=12, duration_s=40.0)
    bound = horizontal_bound(xyz, net, 0.03, [0.0] * 5)[1:]
    for network, at_bound in ((net, True), (compound_network(5), False)):
        sol = solve_recording(path, network, sigma=0.03).solution
        good = sol.flags == 0
        err = np.linalg.norm(sol.positions - xyz[None, :, :2], axis=-1)
        if at_bound:
            assert good[:, 1:].mean() > 0.95
            rmse = np.sqrt(np.array([np.mean(err[good[:, k], k] ** 2) for k in range(1, 5)]))
            assert np.all(rmse / bound <= 1.1), (rmse, bound)
            assert not (good & (err > 0.3)).any()
        else:  # slant ranges taken as horizontal: the integrity test withholds what would be wrong
            assert good[:, 3:].mean() < 0.05, good.mean(axis=0)
            assert not (good & (err > 6 * np.r_[0.0, bound][None, :] + 0.05)).any()


def _reference(ranges: dict, heights: list, height_sigmas: list, sigma: object, rates: list | None,
               ages: dict | None) -> tuple[dict, dict, tuple]:
    """The module docstring's reduction, edge by edge through ``horizontal_sigma``."""
    out, sigmas, bad = {}, {}, []
    climbing = rates is not None and ages and any(rates)
    for (i, j), s in ranges.items():
        s_e = sigma[(i, j)] if isinstance(sigma, dict) else sigma
        dz = heights[i] - heights[j]
        if climbing:
            dz -= (rates[i] - rates[j]) * ages.get((i, j), 0.0)
        if (dz == 0.0 and height_sigmas[i] == 0.0 and height_sigmas[j] == 0.0) or s <= 0.0 or s == math.inf:
            out[(i, j)], sigmas[(i, j)] = s, s_e  # not a range: left for the solver to refuse
        elif not s >= abs(dz):
            bad.append((i, j))
        else:
            out[(i, j)] = math.sqrt(s * s - dz * dz)
            sigmas[(i, j)] = horizontal_sigma(s, dz, s_e, height_sigmas[i] ** 2 + height_sigmas[j] ** 2)
    return out, sigmas, tuple(sorted(bad))


def _same_floats(a: dict, b: dict) -> bool:
    return list(a) == list(b) and all(x == y or (math.isnan(x) and math.isnan(y)) for x, y in
                                      zip(a.values(), b.values(), strict=True))


@settings(max_examples=200, deadline=None)
@given(st.data())
def test_the_reducer_and_horizontal_ranges_give_the_reference_floats_frame_after_frame(data: st.DataObject) -> None:
    """HorizontalReducer keeps the height terms between frames: over a sequence of frames whose
    heights, sigmas, climb rates and edge sets repeat or change, it and horizontal_ranges give
    exactly the floats of the docstring's reduction (bit for bit, inconsistent edges included)."""
    n = data.draw(st.integers(2, 5))
    pairs = [(i, j) for i in range(n) for j in range(i + 1, n)]
    value = st.one_of(st.floats(0.01, 12.0), st.sampled_from([0.5, 1.5, 0.0, -1.0, math.nan, math.inf]))
    heights_of = st.lists(st.sampled_from([0.0, -0.0, 0.5, 1.5, 4.0]), min_size=n, max_size=n)
    sigmas_of = st.lists(st.sampled_from([0.0, 0.05, 0.1]), min_size=n, max_size=n)
    reducer = HorizontalReducer()
    heights, height_sigmas = data.draw(heights_of), data.draw(sigmas_of)
    edges = data.draw(st.lists(st.sampled_from(pairs), min_size=1, unique=True))
    for _ in range(data.draw(st.integers(1, 6))):
        if data.draw(st.booleans()):
            heights, height_sigmas = data.draw(heights_of), data.draw(sigmas_of)
        if data.draw(st.booleans()):
            edges = data.draw(st.lists(st.sampled_from(pairs), min_size=1, unique=True))
        ranges = {e: data.draw(value) for e in edges}
        sigma = data.draw(st.one_of(st.just(0.03), st.fixed_dictionaries({e: st.sampled_from([0.02, 0.03])
                                                                          for e in edges})))
        rates = data.draw(st.one_of(st.none(), st.lists(st.sampled_from([0.0, -0.0, 1.0]), min_size=n, max_size=n)))
        ages = data.draw(st.one_of(st.none(), st.fixed_dictionaries({e: st.floats(0.0, 0.3) for e in edges})))
        want = _reference(ranges, heights, height_sigmas, sigma, rates, ages)
        for got in (reducer(ranges, heights, height_sigmas, sigma, rates, ages),
                    horizontal_ranges(ranges, heights, height_sigmas, sigma, rates, ages)):
            assert _same_floats(got.ranges, want[0]) and _same_floats(got.sigmas, want[1])
            assert got.inconsistent == want[2]
