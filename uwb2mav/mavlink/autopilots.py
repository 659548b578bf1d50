"""Per-autopilot flight rules: modes, readiness, the commands of a start and a landing.

One small class per autopilot, as the publisher has one profile per autopilot. The flight
(``uwb2mav.flight``) runs the same sequence for both and asks these classes what each step
means on that vehicle:

ArduPilot (Copter): wait for an EKF horizontal position (EKF_STATUS_REPORT flags, and the
SYS_STATUS pre-arm health bit), GUIDED (DO_SET_MODE, custom mode 4), arm, NAV_TAKEOFF, see
the climb in LOCAL_POSITION_NED; land with the LAND mode (custom mode 9, disarms itself on
touchdown). GUIDED needs a position once armed (ArduCopter/mode.cpp "requires position"),
arming in GUIDED needs one ("Need Position Estimate"), and NAV_TAKEOFF is accepted only
armed, landed and in GUIDED (ArduCopter/takeoff.cpp ``do_user_takeoff``).

PX4: wait for a local position, stream setpoints above 2 Hz for at least a second (the
offboard proof of life), OFFBOARD (DO_SET_MODE main mode 6), arm, climb by setpoints;
land with MAV_CMD_NAV_LAND (AUTO_LAND, custom mode main 4 sub 6; disarms after
COM_DISARM_LAND).
"""

from __future__ import annotations

from uwb2mav.mavlink.mav import mavlink
from uwb2mav.mavlink.telemetry import VehicleState

FORCE_DISARM = 21196
"""param2 of MAV_CMD_COMPONENT_ARM_DISARM that forces it (both autopilots)."""


class Autopilot:
    """What the flight sequence needs to know about one autopilot family."""

    name = "autopilot"
    flight_mode_name = ""
    land_mode_name = ""
    setpoints_before_mode = False
    """True: the flight mode is refused unless setpoints already stream (PX4 OFFBOARD)."""

    def flight_mode(self) -> int:
        """HEARTBEAT custom_mode of the mode the formation flies in."""
        raise NotImplementedError

    def mode_command(self) -> tuple[int, tuple[float, ...]]:
        raise NotImplementedError

    def land_command(self) -> tuple[int, tuple[float, ...]]:
        raise NotImplementedError

    def takeoff_command(self, altitude_m: float) -> tuple[int, tuple[float, ...]] | None:
        """The command that climbs to ``altitude_m`` (m above the ground); None: climb by setpoints."""
        return None

    def in_land_mode(self, custom_mode: int | None) -> bool:
        raise NotImplementedError

    def position_ok(self, state: VehicleState) -> tuple[bool, str]:
        """(ready, why not): the estimator has the horizontal position the flight mode needs."""
        raise NotImplementedError

    def mode_name(self, custom_mode: int | None) -> str:
        return "unknown" if custom_mode is None else str(custom_mode)

    @staticmethod
    def arm_command(arm: bool, force: bool = False) -> tuple[int, tuple[float, ...]]:
        return mavlink.MAV_CMD_COMPONENT_ARM_DISARM, (1.0 if arm else 0.0, float(FORCE_DISARM) if force else 0.0)


class ArduPilot(Autopilot):
    name = "ardupilot"
    flight_mode_name = "GUIDED"
    land_mode_name = "LAND"
    GUIDED = 4
    LAND = 9
    MODES = {0: "STABILIZE", 2: "ALT_HOLD", 3: "AUTO", 4: "GUIDED", 5: "LOITER", 6: "RTL", 9: "LAND",
             16: "POSHOLD", 17: "BRAKE", 20: "GUIDED_NOGPS", 21: "SMART_RTL"}

    def flight_mode(self) -> int:
        return self.GUIDED

    def mode_command(self) -> tuple[int, tuple[float, ...]]:
        return mavlink.MAV_CMD_DO_SET_MODE, (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(self.GUIDED))

    def land_command(self) -> tuple[int, tuple[float, ...]]:
        return mavlink.MAV_CMD_DO_SET_MODE, (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(self.LAND))

    def takeoff_command(self, altitude_m: float) -> tuple[int, tuple[float, ...]] | None:
        return mavlink.MAV_CMD_NAV_TAKEOFF, (0.0, 0.0, 0.0, 0.0, 0.0, 0.0, float(altitude_m))

    def in_land_mode(self, custom_mode: int | None) -> bool:
        return custom_mode == self.LAND

    def mode_name(self, custom_mode: int | None) -> str:
        return "unknown" if custom_mode is None else self.MODES.get(custom_mode, str(custom_mode))

    def position_ok(self, state: VehicleState) -> tuple[bool, str]:
        flags = state.ekf_flags
        if flags is None:
            return False, "no EKF_STATUS_REPORT yet"
        if state.armed:
            has = flags & (mavlink.EKF_POS_HORIZ_REL | mavlink.EKF_POS_HORIZ_ABS)
            if flags & mavlink.EKF_CONST_POS_MODE:
                has = 0
        else:  # Copter::ekf_has_*_position accepts the predicted position while disarmed
            has = flags & (mavlink.EKF_PRED_POS_HORIZ_REL | mavlink.EKF_PRED_POS_HORIZ_ABS)
        if not has:
            return False, f"EKF has no horizontal position (EKF_STATUS_REPORT flags 0x{flags:x})"
        if state.prearm_ok() is False:
            return False, "pre-arm checks failing (SYS_STATUS)"
        return True, ""


class PX4(Autopilot):
    name = "px4"
    flight_mode_name = "OFFBOARD"
    land_mode_name = "AUTO_LAND"
    setpoints_before_mode = True
    MAIN = {1: "MANUAL", 2: "ALTCTL", 3: "POSCTL", 4: "AUTO", 5: "ACRO", 6: "OFFBOARD", 7: "STABILIZED"}
    OFFBOARD = 6
    AUTO, AUTO_LAND = 4, 6

    def flight_mode(self) -> int:
        return self.OFFBOARD << 16

    def mode_command(self) -> tuple[int, tuple[float, ...]]:
        return mavlink.MAV_CMD_DO_SET_MODE, (float(mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED), float(self.OFFBOARD))

    def land_command(self) -> tuple[int, tuple[float, ...]]:
        return mavlink.MAV_CMD_NAV_LAND, ()

    def in_land_mode(self, custom_mode: int | None) -> bool:
        return self.mode_name(custom_mode) == "AUTO_LAND"

    def mode_name(self, custom_mode: int | None) -> str:
        if custom_mode is None:
            return "unknown"
        main, sub = (custom_mode >> 16) & 0xFF, custom_mode >> 24
        if main == self.AUTO and sub == self.AUTO_LAND:
            return "AUTO_LAND"
        return self.MAIN.get(main, str(custom_mode))

    def position_ok(self, state: VehicleState) -> tuple[bool, str]:
        prearm = state.prearm_ok()
        if prearm is False:
            return False, "pre-arm checks failing (SYS_STATUS): no local position yet"
        if state.age("LOCAL_POSITION_NED") > 1.0:
            return False, "no LOCAL_POSITION_NED"
        return True, ""


AUTOPILOTS: dict[str, type[Autopilot]] = {"ardupilot": ArduPilot, "px4": PX4}


def autopilot_for(profile: str) -> Autopilot:
    """The rules of the autopilot behind a vehicle's publisher profile ("ardupilot", "px4")."""
    try:
        return AUTOPILOTS[profile]()
    except KeyError:
        raise ValueError(f"no autopilot rules for profile {profile!r}") from None
