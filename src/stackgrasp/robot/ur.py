"""A Universal Robots arm (CB3 or e-Series) as the :class:`~stackgrasp.robot.interfaces.Arm`, through ``ur_rtde``.

Rule: every move is checked before it is sent, watched while it runs, and checked again when
it ends; a protective stop, an emergency stop, any other safety stop, a robot mode other
than RUNNING, a control script that stopped or a lost connection is a one-line
:class:`~stackgrasp.robot.interfaces.RobotError` (``UR <host>: protective stop during moveL to
[...]; the arm is stopped, clear it on the pendant``), and the arm is left still.

Interfaces (``ur_rtde`` >= 1.6, the ``robot`` extra; its ports are the UR defaults, fixed):

* ``rtde_receive.RTDEReceiveInterface`` (RTDE, port 30004) for the state: the actual TCP pose
  and joints, robot mode, safety mode and status bits, runtime state;
* ``rtde_control.RTDEControlInterface``, which uploads ur_rtde's control script to the
  script port (30003) and commands it through the RTDE input / output registers:
  ``moveL`` / ``moveJ`` (asynchronous, so that this driver watches the move), ``stopL``,
  ``setTcp`` / ``getTCPOffset``, ``stopScript``, ``reuploadScript``;
* ``dashboard_client.DashboardClient`` (port 29999) only to stop the program when the RTDE
  link is lost during a move.

Frames: ``base`` is the controller's base frame, the frame ``getActualTCPPose`` reports in
(the pendant's *Base* feature). ``hand`` is the controller's TCP: on connect, and again
whenever the control script (re)starts (a program's ``set_tcp`` ends with the program),
``setTcp`` sets it to ``T_flange_tcp`` (``cell.yaml``'s ``arm.tcp_offset``) and
``getTCPOffset`` must read it back. So a ``moveL`` target and ``getActualTCPPose`` are both
``T_base_hand``, and ``moveL`` moves the hand (the fingertips) on a straight line.

Units: metres, radians, seconds; ``move_to`` speed in m/s and acceleration in m/s^2 of the
TCP (ur_rtde's range: (0, 3] m/s, (0, 150] m/s^2), ``move_joints`` in rad/s and rad/s^2 of
the leading joint ((0, 3.14], (0, 40]). Poses are 4x4 ``float64``; on the wire
``[x, y, z, rx, ry, rz]`` with a rotation vector (:func:`~stackgrasp.robot.cell.pose_to_vector`,
:func:`~stackgrasp.robot.cell.pose_from_vector`).

A move (``move_to`` = moveL, ``move_joints`` = moveJ):

1. before: connected, robot mode RUNNING, safety mode NORMAL or REDUCED, and the control
   script running (after a cleared protective stop it is not: it is uploaded again and the
   TCP set again). Otherwise :class:`RobotError` and nothing is sent;
2. the asynchronous ``moveL`` / ``moveJ``; ur_rtde returning False (the script did not take
   the command) is a :class:`RobotError`;
3. during: the same checks every ``poll_s`` until the script reports the move finished
   (its async operation id changed and the operation is no longer running). A fault raises;
   where the control script still runs, ``stopL`` stops the arm first. Past the time
   limit: ``stopL`` and :class:`RobotError`;
4. after: the checks once more and two fresh samples of the state (the receive
   interface's stream may be a cycle behind the control interface's); then True when the
   TCP (joints) reached the target within the tolerances (``settle_s`` allowed for the
   state to catch up), False when the controller ended the move short of it without any
   fault (a stop from elsewhere).

A limit of ur_rtde: each command's handshake with its script (a controller cycle or two)
waits on the control interface's last state, up to ur_rtde's fixed 300 s, if the link drops
inside it. Moves are therefore sent asynchronously and watched here, and after a drop this
driver sends ur_rtde nothing more (it reports the drop and stops the program through the
dashboard).
"""

from __future__ import annotations

import math
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from stackgrasp.robot.cell import CellConfig, pose_from_vector, pose_to_vector
from stackgrasp.robot.interfaces import Arm, RobotError
from stackgrasp.robot.motion import as_rigid_pose, pose_error

__all__ = ["ROBOT_MODES", "SAFETY_MODES", "URArm", "URArmConfig", "URStatus", "require_ur_rtde"]

_EXTRA = 'pip install "stackgrasp[robot]"'

RTDE_PORT = 30004
ROBOT_MODES = {-1: "NO_CONTROLLER", 0: "DISCONNECTED", 1: "CONFIRM_SAFETY", 2: "BOOTING", 3: "POWER_OFF",
               4: "POWER_ON", 5: "IDLE", 6: "BACKDRIVE", 7: "RUNNING", 8: "UPDATING_FIRMWARE"}
"""RTDE ``robot_mode`` values."""
SAFETY_MODES = {1: "NORMAL", 2: "REDUCED", 3: "PROTECTIVE_STOP", 4: "RECOVERY", 5: "SAFEGUARD_STOP",
                6: "SYSTEM_EMERGENCY_STOP", 7: "ROBOT_EMERGENCY_STOP", 8: "VIOLATION", 9: "FAULT",
                10: "VALIDATE_JOINT_ID", 11: "UNDEFINED_SAFETY_MODE", 12: "AUTOMATIC_MODE_SAFEGUARD_STOP",
                13: "SYSTEM_THREE_POSITION_ENABLING_STOP"}
"""RTDE ``safety_mode`` values."""
MODE_RUNNING = 7
STATUS_READS = 5  # URArm.status: reads of the state fields until two in a row agree
SAFETY_OK = (1, 2)
SAFETY_PROTECTIVE, SAFETY_EMERGENCY = 3, (6, 7)
RUNTIME_PLAYING = 2
STATE_VARIABLES = ["timestamp", "actual_q", "actual_TCP_pose", "robot_mode", "safety_mode", "safety_status_bits",
                   "runtime_state", "robot_status_bits"]
"""The RTDE outputs the receive interface asks for."""

TOOL_SPEED_MAX, TOOL_ACCELERATION_MAX = 3.0, 150.0  # ur_rtde's checks on moveL
JOINT_SPEED_MAX, JOINT_ACCELERATION_MAX = 3.14, 40.0  # and on moveJ


def require_ur_rtde() -> tuple[Any, Any, Any]:
    """``(rtde_control, rtde_receive, dashboard_client)``, or a one-line :class:`RobotError` naming the extra."""
    try:
        import dashboard_client
        import rtde_control
        import rtde_receive
    except ImportError as err:
        raise RobotError(f"the UR arm needs ur_rtde ({err}): {_EXTRA}") from None
    return rtde_control, rtde_receive, dashboard_client


@dataclass(frozen=True)
class URArmConfig:
    """Rates, waits and tolerances of :class:`URArm` (module docstring).

    Attributes:
        frequency_hz: RTDE rate; -1 is ur_rtde's default (125 Hz on CB3, 500 Hz on e-Series).
        connect_timeout_s: how long the first TCP connection to port 30004 may take.
        script_start_timeout_s: how long a (re)uploaded control script may take to run.
        move_timeout_s: added to twice the move's trapezoidal duration to give its time limit.
        poll_s: the period of the checks during a move.
        settle_s: after the move ends, how long the state may take to show the target.
        position_tolerance_m, angle_tolerance_rad: "reached" for ``move_to``.
        joint_tolerance_rad: "reached" for ``move_joints`` (every joint).
        stop_deceleration: ``stopL`` deceleration (m/s^2) when this driver stops a move.
    """

    frequency_hz: float = -1.0
    connect_timeout_s: float = 2.0
    script_start_timeout_s: float = 5.0
    move_timeout_s: float = 10.0
    poll_s: float = 0.004
    settle_s: float = 0.1
    position_tolerance_m: float = 1e-3
    angle_tolerance_rad: float = 0.01
    joint_tolerance_rad: float = 1e-3
    stop_deceleration: float = 2.0

    def validate(self) -> URArmConfig:
        if not (self.frequency_hz == -1.0 or self.frequency_hz > 0):
            raise RobotError(f"URArmConfig: frequency_hz must be positive or -1 (ur_rtde's default), got {self.frequency_hz}")
        for name in ("connect_timeout_s", "script_start_timeout_s", "move_timeout_s", "poll_s", "position_tolerance_m",
                     "angle_tolerance_rad", "joint_tolerance_rad", "stop_deceleration"):
            v = getattr(self, name)
            if not (v > 0 and math.isfinite(v)):
                raise RobotError(f"URArmConfig: {name} must be positive, got {v}")
        if not self.settle_s >= 0:
            raise RobotError(f"URArmConfig: settle_s must be >= 0, got {self.settle_s}")
        return self


@dataclass(frozen=True)
class URStatus:
    """The controller's state as RTDE reports it."""

    robot_mode: int
    safety_mode: int
    protective_stop: bool
    emergency_stop: bool
    program_running: bool

    @property
    def robot_mode_name(self) -> str:
        return ROBOT_MODES.get(self.robot_mode, f"mode {self.robot_mode}")

    @property
    def safety_mode_name(self) -> str:
        return SAFETY_MODES.get(self.safety_mode, f"safety mode {self.safety_mode}")


def _one_line(err: BaseException) -> str:
    return " ".join(str(err).split()) or type(err).__name__


def _fmt(v) -> str:
    return "[" + ", ".join(f"{float(x):.4f}" for x in v) + "]"


def _trapezoid_time(length: float, v: float, a: float) -> float:
    return 2.0 * math.sqrt(length / a) if length <= v * v / a else length / v + v / a


class URArm(Arm):
    """A UR arm through ur_rtde (module docstring): ``move_to`` (moveL), ``move_joints`` (moveJ), ``pose``, ``joint_positions``.

    Args:
        host: the controller's address.
        T_flange_tcp: ``(4, 4)`` flange -> TCP (the hand frame); None: the flange itself.
        config: rates, waits and tolerances.

    Connecting checks the robot (mode RUNNING, no safety stop) before it uploads the control
    script, then sets and reads back the TCP. Use it as a context manager or call
    :meth:`close`, which stops the control script and disconnects.

    Raises:
        RobotError: ur_rtde is missing, the controller cannot be reached, the robot is not
            ready, the control script does not start or the TCP does not take.
    """

    def __init__(self, host: str, T_flange_tcp: np.ndarray | None = None, config: URArmConfig | None = None):
        rtde_control, rtde_receive, dashboard_client = require_ur_rtde()
        self.host = str(host)
        self.config = (config or URArmConfig()).validate()
        self.T_flange_tcp = np.eye(4) if T_flange_tcp is None else as_rigid_pose(T_flange_tcp, "T_flange_tcp")
        self.tcp_offset = pose_to_vector(self.T_flange_tcp)
        self._dashboard_client = dashboard_client.DashboardClient
        self._lock = threading.RLock()
        self._recv: Any = None
        self._ctrl: Any = None
        self._probe()
        freq = float(self.config.frequency_hz)
        try:
            self._recv = self._connect("RTDE receive interface",
                                       lambda: rtde_receive.RTDEReceiveInterface(self.host, freq, STATE_VARIABLES))
            self._check("on connect (nothing sent)", moving=False)
            self._ctrl = self._connect("RTDE control interface (uploading its control script)",
                                       lambda: rtde_control.RTDEControlInterface(self.host, freq))
            self._apply_tcp("on connect")
        except BaseException:
            self.close()
            raise

    @classmethod
    def from_cell(cls, cfg: CellConfig, config: URArmConfig | None = None) -> URArm:
        """The arm of a ``cell.yaml``: ``arm.host`` and ``arm.tcp_offset``."""
        return cls(cfg.arm.host, cfg.T_flange_tcp, config)

    # -- connection -----------------------------------------------------------------------

    def _error(self, msg: str) -> RobotError:
        return RobotError(f"UR {self.host}: {msg}")

    def _probe(self) -> None:
        try:
            socket.create_connection((self.host, RTDE_PORT), timeout=self.config.connect_timeout_s).close()
        except OSError as err:
            raise self._error(f"cannot connect to the RTDE interface (port {RTDE_PORT}): {_one_line(err)}; "
                              "is the controller on and the address right?") from None

    def _connect(self, what: str, make: Callable[[], Any]) -> Any:
        try:
            return make()
        except Exception as err:  # ur_rtde raises RuntimeError / ValueError from C++
            raise self._error(f"cannot start the {what}: {_one_line(err)}") from None

    def close(self) -> None:
        """Stop the control script (when it runs) and disconnect; idempotent."""
        with self._lock:
            try:
                # Only with both links up: after a drop, ur_rtde's state is stale and stopScript would wait
                # its fixed 300 s for a program that looks running. A script left running idles, and the
                # next connection stops it first.
                if self._ctrl is not None and self._connected() and self._ctrl.isProgramRunning():
                    self._ctrl.stopScript()
            except Exception:  # closing: nothing left to report to
                pass
            ctrl, recv = self._ctrl, self._recv
            self._ctrl = self._recv = None
            # Dropping the last references runs ur_rtde's destructors, which disconnect (0.5 s each; an
            # explicit disconnect() first would wait twice). No other reference is kept anywhere in this class.
            del ctrl, recv

    def __enter__(self) -> URArm:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _require_open(self) -> None:
        if self._recv is None or self._ctrl is None:
            raise self._error("the arm is closed")

    # -- state --------------------------------------------------------------------------------

    def _connected(self) -> bool:
        return bool(self._recv is not None and self._recv.isConnected()
                    and (self._ctrl is None or self._ctrl.isConnected()))

    def status(self) -> URStatus:
        """Robot mode, safety mode and whether the control script runs; :class:`RobotError` when the connection is lost.

        The receive interface stores each field of a packet as it arrives, so five getters in a row
        can straddle two packets (an emergency stop's flag set, its safety mode not yet): the
        fields are read until two reads in a row agree (at most ``STATUS_READS`` reads; the last
        one then).
        """
        with self._lock:
            if self._recv is None:
                raise self._error("the arm is closed")
            if not self._connected():
                raise self._error("lost the connection (RTDE)")
            last = self._read_status()
            for _ in range(STATUS_READS - 1):
                st = self._read_status()
                if st == last:
                    break
                last = st
            return last

    def _read_status(self) -> URStatus:
        r = self._recv
        return URStatus(int(r.getRobotMode()), int(r.getSafetyMode()), bool(r.isProtectiveStopped()),
                        bool(r.isEmergencyStopped()), int(r.getRuntimeState()) == RUNTIME_PLAYING)

    def pose(self) -> np.ndarray:
        """``T_base_hand`` ``(4, 4)`` from ``getActualTCPPose`` (the controller's TCP is the hand: module docstring)."""
        with self._lock:
            self.status()
            return pose_from_vector(self._recv.getActualTCPPose(), f"UR {self.host}: actual TCP pose")

    def joint_positions(self) -> np.ndarray:
        """The six joint angles ``(6,)`` in radians (``getActualQ``)."""
        with self._lock:
            self.status()
            return np.asarray(self._recv.getActualQ(), dtype=np.float64).reshape(6)

    # -- checks ---------------------------------------------------------------------------------

    def _check(self, when: str, moving: bool) -> URStatus:
        """Raise for a lost connection, a safety stop or a robot mode other than RUNNING (module docstring)."""
        if not self._connected():
            note = self._stop_via_dashboard() if moving else "nothing was moving"
            raise self._error(f"lost the connection {when}; {note}")
        st = self.status()
        problem = None
        if st.emergency_stop or st.safety_mode in SAFETY_EMERGENCY:
            problem = (f"emergency stop ({st.safety_mode_name}) {when}; the arm is stopped, release the emergency stop "
                       "and power the arm on at the pendant")
        elif st.protective_stop or st.safety_mode == SAFETY_PROTECTIVE:
            problem = f"protective stop {when}; the arm is stopped, clear it on the pendant"
        elif st.safety_mode not in SAFETY_OK:
            problem = f"safety mode {st.safety_mode_name} {when}; the arm is stopped, clear it on the pendant"
        elif st.robot_mode != MODE_RUNNING:
            problem = (f"robot mode {st.robot_mode_name}, not RUNNING, {when}; power the arm on and release the brakes "
                       "on the pendant")
        if problem is not None:
            if moving:
                self._halt()
            raise self._error(problem)
        return st

    def _halt(self) -> None:
        """stopL where the control script still runs (best effort: the safety system has usually stopped the arm)."""
        try:
            if self._ctrl is not None and self._connected() and self._ctrl.isProgramRunning():
                self._ctrl.stopL(self.config.stop_deceleration)
        except Exception:
            pass

    def _stop_via_dashboard(self) -> str:
        try:
            db = self._dashboard_client(self.host)
            db.connect(int(self.config.connect_timeout_s * 1000))
            try:
                db.stop()
            finally:
                db.disconnect()
        except Exception as err:
            return (f"the dashboard cannot stop the program either ({_one_line(err)}): the arm may still be moving, "
                    "use the emergency stop")
        return "the dashboard stopped the program, so the arm halts"

    def _apply_tcp(self, when: str) -> None:
        vec = [float(x) for x in self.tcp_offset]
        try:
            ok = self._ctrl.setTcp(vec)
            back = np.asarray(self._ctrl.getTCPOffset(), dtype=np.float64)
        except Exception as err:
            raise self._error(f"setTcp({_fmt(vec)}) {when} failed: {_one_line(err)}") from None
        if not ok or back.shape != (6,) or not np.allclose(back, vec, atol=1e-6):
            raise self._error(f"setTcp({_fmt(vec)}) {when} did not take: the controller reports the TCP "
                              f"{_fmt(back) if back.shape == (6,) else back.tolist()}")

    def _ensure_script(self, when: str) -> None:
        """Upload the control script again when it does not run (and set the TCP again: it ended with the old one)."""
        if self._ctrl.isProgramRunning():
            return
        try:
            self._ctrl.reuploadScript()
        except Exception as err:
            raise self._error(f"cannot upload the control script {when}: {_one_line(err)}") from None
        t_end = time.monotonic() + self.config.script_start_timeout_s
        while not self._ctrl.isProgramRunning():
            self._check(when, moving=False)
            if time.monotonic() > t_end:
                raise self._error(f"the control script does not start {when} (within "
                                  f"{self.config.script_start_timeout_s:g} s; is the robot in remote control?)")
            time.sleep(self.config.poll_s)
        self._apply_tcp(when)

    # -- moves -------------------------------------------------------------------------------------

    @staticmethod
    def _limit(value: object, name: str, unit: str, hi: float) -> float:
        try:
            v = float(value)  # type: ignore[arg-type]
        except (TypeError, ValueError):
            raise RobotError(f"UR move: {name} must be a number, got {value!r}") from None
        if not (0.0 < v <= hi):
            raise RobotError(f"UR move: {name} {v} {unit} is not in (0, {hi:g}] {unit} (ur_rtde's range)")
        return v

    def move_to(self, T_base_hand: np.ndarray, speed: float, acceleration: float) -> bool:
        """moveL of the hand to ``T_base_hand`` ``(4, 4)`` at ``speed`` m/s, ``acceleration`` m/s^2 (module docstring).

        Returns True when the TCP reached the target (within the tolerances), False when the
        controller ended the move short of it without a fault. Raises :class:`RobotError` on
        a fault, a refused command, a stopped control script, a lost connection or a timeout.
        """
        T = as_rigid_pose(T_base_hand, "move_to target")
        v = self._limit(speed, "moveL speed", "m/s", TOOL_SPEED_MAX)
        a = self._limit(acceleration, "moveL acceleration", "m/s^2", TOOL_ACCELERATION_MAX)
        c = self.config

        def reached() -> bool:
            dist, angle = pose_error(self.pose(), T)
            return dist <= c.position_tolerance_m and angle <= c.angle_tolerance_rad

        def length() -> float:
            dist, angle = pose_error(self.pose(), T)
            return dist if dist > 1e-6 else angle

        return self._move("moveL", pose_to_vector(T), v, a, reached, length)

    def move_joints(self, q: np.ndarray, speed: float, acceleration: float) -> bool:
        """moveJ to the joint angles ``q`` ``(6,)`` (radians) at ``speed`` rad/s, ``acceleration`` rad/s^2 of the leading joint.

        Returns and raises as :meth:`move_to` (reached: every joint within ``joint_tolerance_rad``).
        """
        target = np.asarray(q, dtype=np.float64).reshape(-1)
        if target.shape != (6,) or not np.all(np.isfinite(target)):
            raise RobotError(f"UR move_joints: expected 6 finite joint angles (rad), got {q!r}")
        v = self._limit(speed, "moveJ speed", "rad/s", JOINT_SPEED_MAX)
        a = self._limit(acceleration, "moveJ acceleration", "rad/s^2", JOINT_ACCELERATION_MAX)
        tol = self.config.joint_tolerance_rad
        return self._move("moveJ", target, v, a, lambda: float(np.max(np.abs(self.joint_positions() - target))) <= tol,
                          lambda: float(np.max(np.abs(self.joint_positions() - target))))

    def _move(self, kind: str, target: np.ndarray, v: float, a: float, reached: Callable[[], bool],
              length: Callable[[], float]) -> bool:
        c = self.config
        what = f"{kind} to {_fmt(target)}"
        with self._lock:
            self._require_open()
            before = f"before {what} (nothing sent)"
            self._check(before, moving=False)
            self._ensure_script(before)
            limit = 2.0 * _trapezoid_time(length(), v, a) + c.move_timeout_s
            op0 = self._ctrl.getAsyncOperationProgressEx().operationId()
            args = ([float(x) for x in target], v, a, True)  # asynchronous
            try:  # (no local reference to ur_rtde's objects: a kept traceback would keep them connected after close)
                ok = self._ctrl.moveL(*args) if kind == "moveL" else self._ctrl.moveJ(*args)
            except Exception as err:
                raise self._error(f"ur_rtde refused {what}: {_one_line(err)}") from None
            during = f"during {what}"
            if not ok:
                self._check(during, moving=True)
                if not self._ctrl.isProgramRunning():
                    self._script_stopped(f"on {what}")
                raise self._error(f"the control script did not take {what} (ur_rtde {kind} returned False)")
            t_end = time.monotonic() + limit
            started = False
            while True:
                self._check(during, moving=True)
                st = self._ctrl.getAsyncOperationProgressEx()
                started = started or st.operationId() != op0
                if started and not st.isAsyncOperationRunning():
                    break
                if not self._ctrl.isProgramRunning():
                    self._script_stopped(during)
                if time.monotonic() > t_end:
                    self._halt()
                    raise self._error(f"{what} did not finish within {limit:.1f} s; stopped it (stopL)")
                time.sleep(c.poll_s)
            self._check(f"after {what}", moving=False)
            self._fresh_state()
            t_settle = time.monotonic() + c.settle_s
            while not reached():
                if time.monotonic() > t_settle:
                    return False
                time.sleep(c.poll_s)
            return True

    def _fresh_state(self) -> None:
        """Wait for two new receive-interface samples: its stream may be a cycle behind the control interface's."""
        seen = {self._recv.getTimestamp()}
        t_end = time.monotonic() + max(0.1, self.config.settle_s)
        while len(seen) < 3 and time.monotonic() < t_end:
            time.sleep(self.config.poll_s / 2)
            seen.add(self._recv.getTimestamp())

    def _script_stopped(self, when: str) -> None:
        """The control script stopped during a move: report the safety stop behind it when the state shows one."""
        t_end = time.monotonic() + max(0.1, 4 * self.config.poll_s)  # the two RTDE streams arrive a cycle apart
        while time.monotonic() < t_end:
            self._check(when, moving=False)
            time.sleep(self.config.poll_s)
        raise self._error(f"the control script stopped {when} (the target unreachable, a script error or a stop from "
                          "the pendant: see the pendant's log); the arm is stopped")
