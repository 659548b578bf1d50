from __future__ import annotations

import os
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from hypothesis import settings

from sitl.gatttool_emulator import SCENARIO_ENV, Scenario, install_shim
from uwb2mav.bridge import ATTITUDE_MAX_AGE_S, Bridge
from uwb2mav.network import Network, load_network, load_network_dict
from uwb2mav.solver.assembler import Frame
from uwb2mav.solver.localization import Solution
from uwb2mav.stats import TagStats

# Hypothesis's per-example deadline (200 ms) is a wall-clock limit: a busy machine fails it.
settings.register_profile("uwb2mav", deadline=None)
settings.load_profile("uwb2mav")

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"


@pytest.fixture
def paper_network() -> Network:
    return load_network(EXAMPLES / "paper-square.toml")


def two_tag_network() -> Network:
    """Anchors on nodes 0 and 1, tags on nodes 2 and 3."""
    return load_network_dict({
        "format": "uwb2mav-network", "version": 1, "name": "two tags",
        "nodes": [
            {"id": 0, "devices": [{"role": "anchor", "uwb_address": "0x0a00"}]},
            {"id": 1, "devices": [{"role": "anchor", "uwb_address": "0x0a01"}]},
            {"id": 2, "devices": [{"role": "tag", "uwb_address": "0x0b02", "ble_address": "D0:00:00:00:00:02"}]},
            {"id": 3, "devices": [{"role": "tag", "uwb_address": "0x0b03", "ble_address": "D0:00:00:00:00:03"}]},
        ],
    })


def tag_network(n_tags: int, address_types: dict[int, str] | None = None) -> Network:
    """Anchors on nodes 0 and 1, ``n_tags`` tags on nodes 2.. at D0:00:00:00:01:<k>.

    ``address_types`` sets the ``address_type`` key of tag k (0-based).
    """
    types = address_types or {}
    nodes = [{"id": 0, "devices": [{"role": "anchor", "uwb_address": "0x0a00"}]},
             {"id": 1, "devices": [{"role": "anchor", "uwb_address": "0x0a01"}]}]
    for k in range(n_tags):
        dev = {"role": "tag", "uwb_address": f"0x0b{k:02x}", "ble_address": f"D0:00:00:00:01:{k:02X}"}
        if k in types:
            dev["address_type"] = types[k]
        nodes.append({"id": 2 + k, "devices": [dev]})
    return load_network_dict({"format": "uwb2mav-network", "version": 1, "name": f"{n_tags} tags", "nodes": nodes})


def tag_positions(n_tags: int) -> list[list[float]]:
    """Anchors 4 m apart, tags on a row 2.5 m off their axis."""
    return [[0.0, 0.0], [4.0, 0.0]] + [[0.5 + 3.0 * k / max(1, n_tags - 1), 2.5] for k in range(n_tags)]


class EmulatedBle:
    """PATH and scenario set so that pygatt spawns the emulated gatttool."""

    def __init__(self, tmp: Path, monkeypatch: pytest.MonkeyPatch) -> None:
        self.tmp = tmp
        self.monkeypatch = monkeypatch
        self.bin = install_shim(tmp / "bin")
        monkeypatch.setenv("PATH", f"{self.bin}{os.pathsep}{os.environ['PATH']}")
        monkeypatch.setenv("PYTHONPATH", f"{ROOT}{os.pathsep}{os.environ.get('PYTHONPATH', '')}")

    def scenario(self, network: Network, positions: np.ndarray | list, **kwargs: object) -> Scenario:
        sc = Scenario(network=network.to_dict(), positions=np.asarray(positions, float).tolist(), **kwargs)
        path = sc.save(self.tmp / "scenario.json")
        self.monkeypatch.setenv(SCENARIO_ENV, str(path))
        return sc

    @property
    def env(self) -> dict[str, str]:
        return dict(os.environ)


@pytest.fixture
def emulated_ble(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> EmulatedBle:
    return EmulatedBle(tmp_path, monkeypatch)


def uwb2mav_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "uwb2mav.cli", *args]


def assert_undisturbed(s: TagStats, stall_timeout_s: float, rate_hz: float = 10.0) -> None:
    """A fault on the other tag did not reach ``s``: its watchdog never acted, no pause came near the stall
    timeout, and nothing was lost (the stream kept its rate over its whole span).

    A pause of a few hundred ms with every notification delivered afterwards is the test machine's, not
    the transport's: a loaded CI worker stalls all the threads of its process, bumble's loop and
    gatttool's reader included, and the simulated tags send what fell due once they run again."""
    assert (s.resubscribes, s.reconnects) == (0, 0), s.events
    assert all(d < stall_timeout_s for _, d in s.gaps), s.gaps
    assert s.count >= 0.95 * s.span_s * rate_hz, (s.count, s.span_s)


def runqueue_wait_s(pid: int | None = None) -> float:
    """Seconds the calling thread (or process ``pid``'s main thread) has spent runnable but
    waiting for a CPU (Linux ``/proc/thread-self/schedstat``, its second field); 0.0 where the
    kernel does not say.

    A loaded machine's pause shows here, a sleep that overran its timeout does not: wall time
    less this is what a wall-clock bound on one thread's waits can judge."""
    try:
        path = Path("/proc/thread-self/schedstat" if pid is None else f"/proc/{pid}/schedstat")
        return int(path.read_text().split()[1]) / 1e9
    except (OSError, IndexError, ValueError):
        return 0.0


def wait_until(cond: Callable[[], object], timeout_s: float = 15.0, poll_s: float = 0.01) -> bool:
    """Poll ``cond`` every ``poll_s`` (10 ms) until it is true (True) or ``timeout_s`` has passed (False).

    ``poll_s`` longer for a ``cond`` that asks another process (a ``ProcessFleet``'s vehicle)."""
    deadline = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > deadline:
            return False
        time.sleep(poll_s)
    return True


class SentPoses:
    """A bridge listener: per vehicle node, the frame solutions a pose went out for, and for each
    good frame withheld, how old that vehicle's ATTITUDE was when the frame was handled (seconds).

    A listener runs right after the frame's poses went out, so a pose counted in
    ``bridge.stats.sent`` since the previous frame is this frame's. On a loaded machine a pause
    of the test's process (its mock vehicles' threads and the bridge's link reader with it) of
    more than ``ATTITUDE_MAX_AGE_S`` leaves a vehicle's ATTITUDE stale, and the bridge rightly
    withholds the frames it catches up on; ``assert_withheld_only_for_stale_attitude`` tells that
    from a bridge that withholds a pose it had everything for."""

    def __init__(self, bridge: Bridge) -> None:
        self.bridge = bridge
        self.sent: dict[int, list[Solution]] = {k: [] for k in bridge.vehicle_states}
        self.withheld_ages: dict[int, list[float]] = {k: [] for k in bridge.vehicle_states}
        self._counts = dict(bridge.stats.sent)
        bridge.listeners.append(self)

    def __call__(self, _frame: Frame, solution: Solution) -> None:
        now = time.monotonic()  # after the bridge's look at the ages: each age here is at least that one
        for k, state in self.bridge.vehicle_states.items():
            n = self.bridge.stats.sent.get(k, 0)
            if n > self._counts.get(k, 0):
                self.sent[k].append(solution)
            elif solution.good(k):
                self.withheld_ages[k].append(state.age("ATTITUDE", now))
            self._counts[k] = n

    def assert_withheld_only_for_stale_attitude(self) -> None:
        """Every good frame without a pose had its vehicle's ATTITUDE older than ATTITUDE_MAX_AGE_S:
        a pose withheld with a fresh ATTITUDE, or for any other reason, fails."""
        for k, ages in self.withheld_ages.items():
            assert all(a > ATTITUDE_MAX_AGE_S for a in ages), (k, ages)
        assert set(self.bridge.stats.withheld_why) <= {"no ATTITUDE", "unlocated or flagged"}, \
            self.bridge.stats.withheld_why
