"""The two ODrive wheel axes as the rover's :class:`~drivers.interfaces.Actuator`."""

from __future__ import annotations

import asyncio
import logging
import math
import time

from drivers.interfaces import Actuator, DriverOperationError, DriverTimeoutError, Fault
from drivers.odrive.link import OdriveCanLink, RateLimitedLog
from drivers.odrive.protocol import (
    CMD_CLEAR_ERRORS,
    CMD_SET_AXIS_STATE,
    CMD_SET_CONTROLLER_MODE,
    CMD_SET_INPUT_VEL,
    MAX_COMMAND_TURNS_PER_S,
    SIDES,
    AxisState,
    ControlMode,
    InputMode,
)
from service.tracking.types import DriveCommand, WheelFeedback, WheelSpeeds

logger = logging.getLogger(__name__)


class OdriveWheels(Actuator):
    """The two wheel axes as the rover's actuator.

    ``arm_timeout_s`` bounds :meth:`arm` (errors cleared, then closed-loop
    control confirmed by the heartbeats of both axes). A mean receive lag above
    ``max_receive_lag_s`` is a fault: the daemon would act on a picture of the
    axes that is that old.
    """

    name = "odrive_wheels"

    def __init__(self, link: OdriveCanLink, *, arm_timeout_s: float = 2.0,
                 disarm_confirm_timeout_s: float = 0.5, max_receive_lag_s: float = math.inf) -> None:
        if not arm_timeout_s > 0.0:
            raise ValueError(f"arm_timeout_s must be > 0, got {arm_timeout_s!r}")
        self._link = link
        self._arm_timeout_s = arm_timeout_s
        self._disarm_confirm_timeout_s = disarm_confirm_timeout_s
        self._max_receive_lag_s = max_receive_lag_s
        self._armed = False
        #: Heartbeat counts at arming: later heartbeats must still say closed loop.
        self._armed_counts: dict[str, int] = {}
        self._log = RateLimitedLog()
        #: The last feedback and the two axis snapshots it was made from (asked for several times a
        #: cycle; made anew only when an axis record changed, which gives it a new snapshot).
        self._feedback: tuple[object, object, WheelFeedback | None] | None = None

    @property
    def armed(self) -> bool:
        return self._armed

    def _label(self, side: str) -> str:
        return f"ODrive node {self._link.axis(side).node_id} ({side})"

    async def wait_available(self) -> None:
        link = self._link
        await link.wait_for(lambda: all(link.axis_alive(side) for side in SIDES), None)
        if not all(link.axis_alive(side) for side in SIDES):
            raise DriverOperationError(f"{link.name}: link closed while waiting for the axes")
        logger.info("both ODrive axes heard: %s", ", ".join(self._describe(side) for side in SIDES))

    def describe(self) -> str:
        link = self._link
        heard = []
        for side in SIDES:
            axis = link.axis(side)
            heard.append(f"{side} node {axis.node_id} " + (f"heard ({axis.heartbeat_count} heartbeats, "
                         f"{'alive' if link.axis_alive(side) else 'silent now'})" if axis.heartbeat_count
                         else "never heard"))
        text = f"ODrive axes on CAN {link.interface}/{link.channel}: " + ", ".join(heard)
        down = link.down
        return text + (f"; {down}" if down else "")

    def _describe(self, side: str) -> str:
        axis = self._link.axis(side)
        return (f"{self._label(side)} {self._link.state_name(axis.axis_state)}"
                f" error 0x{axis.axis_error:08X}")

    def _zero_velocity(self) -> None:
        for side in SIDES:
            self._link.send_to_axis(side, CMD_SET_INPUT_VEL, {"Input_Vel": 0.0, "Input_Torque_FF": 0.0})

    def _request_state(self, side: str, state: AxisState) -> None:
        self._link.send_to_axis(side, CMD_SET_AXIS_STATE, {"Axis_Requested_State": int(state)})

    def _request_closed_loop(self, side: str) -> None:
        link = self._link
        link.send_to_axis(side, CMD_SET_CONTROLLER_MODE, {
            "Control_Mode": int(ControlMode.VELOCITY_CONTROL),
            "Input_Mode": int(InputMode.PASSTHROUGH),
        })
        link.send_to_axis(side, CMD_SET_INPUT_VEL, {"Input_Vel": 0.0, "Input_Torque_FF": 0.0})
        self._request_state(side, AxisState.CLOSED_LOOP_CONTROL)

    def _idle_best_effort(self) -> None:
        self._zero_velocity()
        for side in SIDES:
            self._request_state(side, AxisState.IDLE)

    async def arm(self) -> None:
        link = self._link
        loop = asyncio.get_running_loop()
        deadline = loop.time() + self._arm_timeout_s
        self._armed = False

        def remaining() -> float:
            return max(0.0, deadline - loop.time())

        if not await link.wait_for(lambda: all(link.axis_alive(s) for s in SIDES), remaining()):
            silent = [self._label(s) for s in SIDES if not link.axis_alive(s)]
            raise DriverTimeoutError(f"arm: no heartbeat from {', '.join(silent)} within {self._arm_timeout_s:.2f} s")

        errored = [s for s in SIDES if link.axis(s).axis_error]
        if errored:
            counts = {s: link.axis(s).heartbeat_count for s in errored}
            for side in errored:
                axis = link.axis(side)
                logger.info("arm: clearing error 0x%08X (%s) on %s", axis.axis_error,
                            link.describe_errors(axis.axis_error), self._label(side))
                link.send_to_axis(side, CMD_CLEAR_ERRORS, {"Identify": 0})

            def cleared() -> bool:
                return all(link.axis(s).heartbeat_count > counts[s] and not link.axis(s).axis_error for s in errored)

            def decided() -> bool:
                # One heartbeat may have left the axis before the clear did; the second one tells.
                return cleared() or any(
                    link.axis(s).heartbeat_count >= counts[s] + 2 and link.axis(s).axis_error for s in errored)

            await link.wait_for(decided, remaining())
            if not cleared():
                for side in errored:
                    axis = link.axis(side)
                    if axis.axis_error:
                        raise DriverOperationError(
                            f"arm: {self._label(side)} still reports axis error 0x{axis.axis_error:08X} "
                            f"({link.describe_errors(axis.axis_error)}) after Clear_Errors"
                        )
                raise DriverTimeoutError(
                    f"arm: no heartbeat after Clear_Errors from {', '.join(self._label(s) for s in errored)}"
                )

        counts = {s: link.axis(s).heartbeat_count for s in SIDES}
        for side in SIDES:
            self._request_closed_loop(side)
        last_request = loop.time()

        def confirmed(side: str) -> bool:
            axis = link.axis(side)
            return axis.heartbeat_count > counts[side] and axis.axis_state == AxisState.CLOSED_LOOP_CONTROL

        def settled() -> bool:
            return all(confirmed(s) for s in SIDES) or any(
                link.axis(s).heartbeat_count > counts[s] and link.axis(s).axis_error for s in SIDES)

        while True:
            for side in SIDES:
                axis = link.axis(side)
                if axis.heartbeat_count > counts[side] and axis.axis_error:
                    self._idle_best_effort()
                    raise DriverOperationError(
                        f"arm: {self._label(side)} reports axis error 0x{axis.axis_error:08X} "
                        f"({link.describe_errors(axis.axis_error)}) instead of entering CLOSED_LOOP_CONTROL"
                    )
            if all(confirmed(s) for s in SIDES):
                break
            if remaining() <= 0.0 or not link.is_open:
                self._idle_best_effort()
                pending = [s for s in SIDES if not confirmed(s)]
                detail = "; ".join(f"{self._label(s)} last said {self._link.state_name(link.axis(s).axis_state)}"
                                   for s in pending)
                raise DriverTimeoutError(
                    f"arm: CLOSED_LOOP_CONTROL not confirmed within {self._arm_timeout_s:.2f} s: {detail}"
                )
            await link.wait_for(settled, min(0.1, remaining()))
            # Keep the axes' watchdog fed while waiting, and repeat a request that may have been lost.
            self._zero_velocity()
            if loop.time() - last_request > 0.5:
                for side in SIDES:
                    if not confirmed(side):
                        self._request_closed_loop(side)
                last_request = loop.time()

        self._armed_counts = {s: link.axis(s).heartbeat_count for s in SIDES}
        self._armed = True
        logger.info("armed: %s", ", ".join(self._describe(side) for side in SIDES))

    def send(self, command: DriveCommand) -> None:
        link = self._link
        if not self._armed:
            link.count_event("commands_while_disarmed")
            return
        wheels = command.wheels
        left = link.motor_turns_per_s("left", wheels.left_radps)
        right = link.motor_turns_per_s("right", wheels.right_radps)
        if not (math.isfinite(left) and math.isfinite(right) and abs(left) <= MAX_COMMAND_TURNS_PER_S
                and abs(right) <= MAX_COMMAND_TURNS_PER_S):
            link.count_event("nonfinite_commands")
            self._log.log("nonfinite", logging.ERROR,
                          "wheel command ignored: left %r rad/s, right %r rad/s", wheels.left_radps,
                          wheels.right_radps)
            return
        link.send_to_axis("left", CMD_SET_INPUT_VEL, {"Input_Vel": left, "Input_Torque_FF": 0.0})
        link.send_to_axis("right", CMD_SET_INPUT_VEL, {"Input_Vel": right, "Input_Torque_FF": 0.0})

    async def disarm(self) -> None:
        link = self._link
        self._armed = False
        try:
            self._idle_best_effort()
            alive = [s for s in SIDES if link.axis_alive(s)]
            if not alive or not link.is_open:
                return
            ok = await link.wait_for(
                lambda: all(link.axis(s).axis_state == AxisState.IDLE for s in alive),
                self._disarm_confirm_timeout_s,
            )
            if ok:
                logger.info("disarmed: %s", ", ".join(self._describe(side) for side in SIDES))
            else:
                logger.warning("disarm: IDLE not confirmed within %.2f s: %s", self._disarm_confirm_timeout_s,
                               ", ".join(self._describe(side) for side in SIDES))
        except Exception:
            logger.exception("disarm failed (best effort)")

    def feedback(self) -> WheelFeedback | None:
        left, right = self._link.axes()
        cached = self._feedback
        if cached is not None and cached[0] is left and cached[1] is right:
            return cached[2]
        feedback = None
        if (left.wheel_vel_radps is not None and right.wheel_vel_radps is not None
                and left.estimate_monotonic_s is not None and right.estimate_monotonic_s is not None):
            feedback = WheelFeedback(
                speeds=WheelSpeeds(left_radps=left.wheel_vel_radps, right_radps=right.wheel_vel_radps),
                left_pos_rad=left.wheel_pos_rad,
                right_pos_rad=right.wheel_pos_rad,
                measured_monotonic_s=max(left.estimate_monotonic_s, right.estimate_monotonic_s),
            )
        self._feedback = (left, right, feedback)
        return feedback

    def fault(self) -> Fault | None:
        link = self._link
        now = time.monotonic()
        down = link.down
        if down is not None:
            return Fault(down)
        if link.receive_failed is not None:
            return Fault(f"CAN {link.channel}: receiving stopped: {link.receive_failed}")
        lag_s = link.receive_lag_s
        if lag_s is not None and lag_s > self._max_receive_lag_s:
            return Fault(f"CAN {link.channel}: the receive path is {lag_s:.3f} s behind the wire (mean over "
                         f"the last half second; limit {self._max_receive_lag_s:.3f} s): frames arrive faster "
                         "than they are handled")
        if link.bus_off:
            return Fault(f"CAN {link.channel}: controller is bus-off")
        opened = link.opened_monotonic_s
        axes = tuple((side, link.axis(side)) for side in SIDES)  # one snapshot of each axis for every check below
        for side, axis in axes:
            if axis.heartbeat_monotonic_s is None:
                if opened is not None and now - opened > link.heartbeat_timeout_s:
                    return Fault(f"{self._label(side)}: no heartbeat heard since the link opened")
                continue
            age = now - axis.heartbeat_monotonic_s
            if age > link.heartbeat_timeout_s:
                return Fault(f"{self._label(side)}: no heartbeat for {age:.2f} s "
                             f"(timeout {link.heartbeat_timeout_s:.2f} s)")
        for side, axis in axes:
            if axis.axis_error:
                text = (f"{self._label(side)} reports axis error 0x{axis.axis_error:08X} "
                        f"({link.describe_errors(axis.axis_error)}), state {link.state_name(axis.axis_state)}")
                if axis.disarm_reason:
                    text += f", disarm reason 0x{axis.disarm_reason:08X} ({link.describe_errors(axis.disarm_reason)})"
                return Fault(text)
        if self._armed:
            for side, axis in axes:
                if (axis.heartbeat_count > self._armed_counts.get(side, 0)
                        and axis.axis_state != AxisState.CLOSED_LOOP_CONTROL):
                    return Fault(f"{self._label(side)} left closed-loop control on its own: "
                                 f"now {link.state_name(axis.axis_state)}")
        return None


