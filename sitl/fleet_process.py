"""The mock vehicles stepped in a child process, as a flight controller runs on its own processor.

A ``Fleet`` thread shares the test's Python process, and so its GIL, with the bridge, the
simulated radios and the solver: on a loaded machine it is starved and the world freezes
(vehicles stop moving and reporting while the radios range on), which a real vehicle never
does. ``ProcessFleet`` runs the same ``MockVehicle`` objects, with the same rules, in a child
process of their own; between them and the bridge only real UDP on 127.0.0.1, as before.

The parent sees each vehicle through a ``RemoteVehicle``:

- its kinematics (vehicle time, the ``time.monotonic()`` of its last step, true position and
  velocity, estimate, yaw, armed), written by the child after every step into shared memory,
  so the simulated radios read the truth without a round trip;
- any other attribute by request: a get, a set or a method call goes down a pipe and is
  served by the child between two steps, under the vehicle's lock (``update`` sets several
  attributes at once). Before ``start`` sets and calls are queued and applied before the first
  step; after ``stop`` gets answer from the vehicles' last state, sent back by the child.

``programs`` (picklable objects with ``step(vehicle)``) run in the child after each step of
their vehicle: a scripted manoeuvre flown on the vehicle's own clock (``ClimbAndDescend``),
not by a parent thread that may be late.
"""

from __future__ import annotations

import multiprocessing as mp
import pickle
import signal
import threading
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from .vehicle import Faults, Limits, MockVehicle

_KIN = ("t", "mono", "x", "y", "z", "vx", "vy", "vz", "ex", "ey", "ez", "yaw", "armed")
"""Per vehicle, the doubles of the shared kinematics row."""
_READY_TIMEOUT_S = 120.0
"""How long the child may take to import and bind its ports (a loaded machine: generous)."""
_REPLY_TIMEOUT_S = 60.0
_STATE_SKIP = {"conn", "mav", "lock", "rng", "_inbox", "_outbox"}


@dataclass(frozen=True)
class VehicleSpec:
    """The ``MockVehicle`` constructor's arguments (built in the child)."""

    system_id: int
    port: int
    flavour: str = "ardupilot"
    position_ned: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw_rad: float = 0.0
    rates_hz: dict[str, float] | None = None
    limits: Limits | None = None
    faults: Faults | None = None
    seed: int = 0
    ekf_start_s: float = 3.0
    stream_on_request: bool = False

    def build(self) -> MockVehicle:
        return MockVehicle(self.system_id, self.port, self.flavour, self.position_ned, self.yaw_rad, self.rates_hz,
                           self.limits, self.faults, self.seed, self.ekf_start_s, self.stream_on_request)


@dataclass
class ClimbAndDescend:
    """Once the vehicle has fused ``start_after_poses`` external-navigation poses (its position
    estimate is up, as before a real take-off), arm, climb at ``rate_ms`` to ``top_m`` above
    take-off, descend at ``rate_ms`` to ``bottom_m`` and hold there (metres, m/s; on the
    vehicle's clock; each turn at the step the height is passed, within rate * dt).
    ``phase``: wait, up, down, hold."""

    rate_ms: float
    top_m: float
    bottom_m: float
    start_after_poses: int = 0
    phase: str = field(default="wait")

    def step(self, v: MockVehicle) -> None:
        if self.phase == "wait" and v.counters.odometry_fused >= self.start_after_poses:
            self.phase, v.armed, v.target_pos = "up", True, None
            v.target_vel = np.array([0.0, 0.0, -self.rate_ms])
        elif self.phase == "up" and v.true_pos[2] <= -self.top_m:
            self.phase, v.target_vel = "down", np.array([0.0, 0.0, self.rate_ms])
        elif self.phase == "down" and v.true_pos[2] >= -self.bottom_m:
            self.phase, v.target_vel, v.target_pos = "hold", np.zeros(3), v.true_pos.copy()


def _state(v: MockVehicle) -> dict[str, Any]:
    """A vehicle's picklable attributes and its state properties."""
    out: dict[str, Any] = {}
    for name, value in vars(v).items():
        if name in _STATE_SKIP:
            continue
        try:
            pickle.dumps(value)
        except Exception:  # noqa: BLE001 - an unpicklable attribute is simply not kept
            continue
        out[name] = value
    out.update(landed=v.landed, mode_name=v.mode_name, estimate=v.estimate.copy())
    return out


def _write(rows: Any, at: int, v: MockVehicle) -> None:
    rows[at:at + len(_KIN)] = [v.t, time.monotonic(), *v.true_pos, *v.true_vel, *v.estimate, v.yaw, float(v.armed)]


def _serve(vehicles: dict[int, MockVehicle], request: tuple[Any, ...]) -> Any:
    op, sysid, *args = request
    v = vehicles[sysid]
    with v.lock:
        if op == "get":
            return getattr(v, args[0])
        if op == "set":
            for name, value in args[0].items():
                setattr(v, name, value)
            return None
        if op == "call":
            name, a, kw = args
            if name == "reboot":  # takes the vehicle's lock itself
                v.lock.release()
                try:
                    return v.reboot()
                finally:
                    v.lock.acquire()
            return getattr(v, name)(*a, **kw)
    raise ValueError(f"fleet request: unknown operation {op!r}")


def _child(specs: list[VehicleSpec], rate_hz: float, programs: dict[int, Any], queued: list[tuple[Any, ...]],
           shared: Any, conn: Any) -> None:
    # a terminal's Ctrl-C reaches the whole process group: the autopilots fly on while the parent
    # lands them; the child ends on the parent's stop, or when the parent is gone (the pipe closes)
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    vehicles = {s.system_id: s.build() for s in specs}
    order = [s.system_id for s in specs]
    width = len(_KIN)
    for request in queued:
        _serve(vehicles, request)
    rows = shared.get_obj()
    for k, sysid in enumerate(order):
        _write(rows, k * width, vehicles[sysid])
    conn.send(("ready", None))
    dt = 1.0 / rate_hz
    next_t = time.monotonic()
    try:
        while True:
            while conn.poll(0):
                try:
                    request = conn.recv()
                except (EOFError, OSError):
                    return
                if request[0] == "stop":
                    conn.send(("state", {sysid: _state(v) for sysid, v in vehicles.items()}))
                    return
                try:
                    conn.send(("ok", _serve(vehicles, request)))
                except Exception as exc:  # noqa: BLE001 - raised again in the parent
                    conn.send(("error", exc))
            for k, sysid in enumerate(order):
                v = vehicles[sysid]
                v.step(dt)
                program = programs.get(sysid)
                if program is not None:
                    with v.lock:
                        program.step(v)
                with shared.get_lock():
                    _write(rows, k * width, v)
            next_t += dt
            delay = next_t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            elif delay < -0.5:
                next_t = time.monotonic()
    finally:
        for v in vehicles.values():
            v.close()


class RemoteVehicle:
    """A ``MockVehicle`` in the fleet's child process, seen from the parent (module docstring)."""

    def __init__(self, fleet: ProcessFleet, index: int, spec: VehicleSpec) -> None:
        object.__setattr__(self, "_fleet", fleet)
        object.__setattr__(self, "_index", index)
        object.__setattr__(self, "system_id", spec.system_id)
        object.__setattr__(self, "port", spec.port)
        object.__setattr__(self, "flavour", spec.flavour)

    def kinematics(self) -> tuple[float, float, np.ndarray, np.ndarray]:
        """(vehicle time s, time.monotonic() of that step, true NED position m, true NED velocity m/s),
        all of one step."""
        row = self._fleet._row(self._index)
        return row[0], row[1], row[2:5], row[5:8]

    @property
    def t(self) -> float:
        return float(self._fleet._row(self._index)[0])

    @property
    def true_pos(self) -> np.ndarray:
        return self._fleet._row(self._index)[2:5]

    @property
    def true_vel(self) -> np.ndarray:
        return self._fleet._row(self._index)[5:8]

    @property
    def estimate(self) -> np.ndarray:
        return self._fleet._row(self._index)[8:11]

    @property
    def yaw(self) -> float:
        return float(self._fleet._row(self._index)[11])

    @property
    def armed(self) -> bool:
        return bool(self._fleet._row(self._index)[12])

    def __getattr__(self, name: str) -> Any:
        if name.startswith("_"):
            raise AttributeError(name)
        return self._fleet._request(("get", self.system_id, name))

    def __setattr__(self, name: str, value: Any) -> None:
        self.update(**{name: value})

    def update(self, **attrs: Any) -> None:
        """Set these attributes at once, between two steps."""
        self._fleet._request(("set", self.system_id, attrs))

    def call(self, name: str, *args: Any, **kwargs: Any) -> Any:
        return self._fleet._request(("call", self.system_id, name, args, kwargs))

    def reboot(self) -> None:
        self.call("reboot")

    def close(self) -> None:
        """The child closes its vehicles' links when the fleet stops."""


class ProcessFleet:
    """Steps mock vehicles at ``rate_hz`` in real time in a child process (module docstring)."""

    def __init__(self, specs: list[VehicleSpec], rate_hz: float = 100.0,
                 programs: dict[int, Any] | None = None) -> None:
        self.specs = list(specs)
        self.rate_hz = rate_hz
        self.dt = 1.0 / rate_hz
        self.programs = dict(programs or {})
        """system id -> program, run in the child after each step of that vehicle (set before ``start``)."""
        self._ctx = mp.get_context("spawn")
        self._shared = self._ctx.Array("d", len(self.specs) * len(_KIN))
        width = len(_KIN)
        for k, s in enumerate(self.specs):
            self._shared[k * width:(k + 1) * width] = [0.0, time.monotonic(), *s.position_ned, 0.0, 0.0, 0.0,
                                                       *s.position_ned, s.yaw_rad, 0.0]
        self._queued: list[tuple[Any, ...]] = []
        self._final: dict[int, dict[str, Any]] | None = None
        self._conn: Any = None
        self._process: Any = None
        self._pipe_lock = threading.Lock()
        self.vehicles = [RemoteVehicle(self, k, s) for k, s in enumerate(self.specs)]

    def by_sysid(self, sysid: int) -> RemoteVehicle:
        return next(v for v in self.vehicles if v.system_id == sysid)

    def _row(self, index: int) -> np.ndarray:
        width = len(_KIN)
        return np.array(self._shared[index * width:(index + 1) * width])  # the synchronized slice: one step

    def _request(self, request: tuple[Any, ...]) -> Any:
        if self._process is None:
            if self._final is not None and request[0] == "get":
                state = self._final[request[1]]
                if request[2] not in state:
                    raise AttributeError(f"vehicle {request[1]}: {request[2]!r} not kept after the fleet stopped")
                return state[request[2]]
            if request[0] == "get":
                raise RuntimeError(f"vehicle {request[1]}: {request[2]!r} is known only once the fleet runs")
            self._queued.append(request)
            return None
        with self._pipe_lock:
            self._conn.send(request)
            if not self._conn.poll(_REPLY_TIMEOUT_S):
                raise TimeoutError(f"fleet process: no answer to {request[0]} {request[2]!r} in {_REPLY_TIMEOUT_S} s")
            kind, value = self._conn.recv()
        if kind == "error":
            raise value
        return value

    def start(self) -> ProcessFleet:
        parent, child = self._ctx.Pipe()
        self._process = self._ctx.Process(target=_child, name="fleet", daemon=True,
                                          args=(self.specs, self.rate_hz, self.programs, self._queued,
                                                self._shared, child))
        self._process.start()
        child.close()
        self._conn = parent
        if not parent.poll(_READY_TIMEOUT_S):
            self._process.kill()
            raise TimeoutError(f"fleet process not ready in {_READY_TIMEOUT_S} s")
        kind, _ = parent.recv()
        if kind != "ready":
            raise RuntimeError(f"fleet process: {kind}")
        self._queued = []
        return self

    def true_positions_ned(self) -> np.ndarray:
        return np.array([v.true_pos for v in self.vehicles])

    def stop(self) -> None:
        if self._process is None:
            return
        try:
            with self._pipe_lock:
                self._conn.send(("stop",))
                if self._conn.poll(_REPLY_TIMEOUT_S):
                    kind, value = self._conn.recv()
                    if kind == "state":
                        self._final = value
        except (OSError, EOFError):
            pass
        self._process.join(timeout=10.0)
        if self._process.is_alive():
            self._process.kill()
            self._process.join()
        self._conn.close()
        self._process = None

    def __enter__(self) -> ProcessFleet:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
