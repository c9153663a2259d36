"""Robotiq 2F-85 through the Robotiq URCap's socket server (TCP port 63352 of the UR controller).

Protocol (ASCII, one command per line, ``\\n``-terminated):

* ``SET VAR value [VAR value ...]`` -> ``ack`` (several registers in one command);
* ``GET VAR`` -> ``VAR value``.

Registers used: ``ACT`` (activate 0/1), ``GTO`` (go to the requested position 0/1), ``ATR``
(automatic release, 0), ``POS`` (requested position 0 = open .. 255 = closed), ``SPE`` and
``FOR`` (speed and force 0..255); read: ``STA`` (0 reset, 1 activating, 3 active), ``PRE``
(the position request the gripper acknowledged), ``POS`` (the position it is at), ``OBJ``
(0 moving, 1 stopped on an object while opening, 2 while closing, 3 at the requested
position with no object) and ``FLT`` (fault code, 0 = none).

Activation: ``SET ACT 0`` and ``SET ATR 0`` (reset) until ``STA`` reads 0, then ``SET ACT 1``
until ``STA`` reads 3. A move: ``SET POS p SPE s FOR f GTO 1``, wait until ``PRE`` echoes ``p``
(the request was taken), then until ``OBJ`` is non-zero (the fingers stopped). Every read and
wait has a timeout; a timeout, a refused ``SET`` (a reply other than ``ack``), a non-zero ``FLT``
or a closed socket raises :class:`~stackgrasp.robot.interfaces.RobotError` naming the register.

Units at the interface are SI: the jaw opening in metres (the 2F-85's 0..85 mm mapped linearly
onto positions ``pos_open`` .. ``pos_closed``), speed in m/s of each finger
(20..150 mm/s -> 0..255) and force in newtons (20..235 N -> 0..255), clamped to those ranges.
"""

from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass

from stackgrasp.errors import StackgraspError
from stackgrasp.robot.interfaces import Gripper, RobotError

__all__ = ["Robotiq2F85", "Robotiq2F85Config", "URCapClient", "URCAP_PORT"]

URCAP_PORT = 63352
OBJ_MOVING, OBJ_OPENING, OBJ_CLOSING, OBJ_AT_REQUEST = 0, 1, 2, 3
STA_RESET, STA_ACTIVE = 0, 3


class URCapClient:
    """The socket protocol (module docstring): ``set(POS=..., GTO=1)``, ``get('STA')``; thread-safe.

    Raises:
        RobotError: the server cannot be reached, does not answer within ``timeout`` seconds,
        closes the connection or answers something else than the protocol's reply.
    """

    def __init__(self, host: str, port: int = URCAP_PORT, timeout: float = 2.0):
        self.host, self.port, self.timeout = host, int(port), float(timeout)
        self._lock = threading.Lock()
        self._buf = b""
        try:
            self._sock = socket.create_connection((host, self.port), timeout=self.timeout)
        except OSError as err:
            raise RobotError(f"Robotiq URCap at {host}:{port}: cannot connect ({err})") from None
        self._sock.settimeout(self.timeout)

    def close(self) -> None:
        try:
            self._sock.close()
        except OSError:
            pass

    def __enter__(self) -> URCapClient:
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def _exchange(self, line: str) -> str:
        with self._lock:
            try:
                self._sock.sendall((line + "\n").encode("ascii"))
                while b"\n" not in self._buf:
                    chunk = self._sock.recv(1024)
                    if not chunk:
                        raise RobotError(f"Robotiq URCap at {self.host}:{self.port}: connection closed after {line!r}")
                    self._buf += chunk
            except socket.timeout:
                raise RobotError(f"Robotiq URCap at {self.host}:{self.port}: no reply to {line!r} within {self.timeout:g} s") from None
            except OSError as err:
                raise RobotError(f"Robotiq URCap at {self.host}:{self.port}: {err} (sending {line!r})") from None
            reply, self._buf = self._buf.split(b"\n", 1)
        return reply.decode("ascii", "replace").strip()

    def set(self, **registers: int) -> None:
        """``SET`` one or more registers (in the order given)."""
        if not registers:
            raise ValueError("set: no register given")
        line = "SET " + " ".join(f"{k} {int(v)}" for k, v in registers.items())
        reply = self._exchange(line)
        if reply != "ack":
            raise RobotError(f"Robotiq URCap refused {line!r}: replied {reply!r}")

    def get(self, register: str) -> int:
        """``GET`` one register's integer value."""
        reply = self._exchange(f"GET {register}")
        parts = reply.split()
        if len(parts) != 2 or parts[0] != register:
            raise RobotError(f"Robotiq URCap: expected '{register} <value>' to 'GET {register}', got {reply!r}")
        try:
            return int(parts[1])
        except ValueError:
            raise RobotError(f"Robotiq URCap: {register} value {parts[1]!r} is not an integer") from None


@dataclass(frozen=True)
class Robotiq2F85Config:
    """The 2F-85's ranges and the driver's waits (module docstring)."""

    stroke_m: float = 0.085
    pos_open: int = 0
    pos_closed: int = 227  # the register where the pads touch (calibrate per unit; 2F-85s read ~225-230)
    speed_range_mps: tuple[float, float] = (0.020, 0.150)
    force_range_n: tuple[float, float] = (20.0, 235.0)
    default_speed_mps: float = 0.10
    default_force_n: float = 60.0
    move_timeout_s: float = 5.0
    activation_timeout_s: float = 10.0
    poll_s: float = 0.01

    def validate(self) -> Robotiq2F85Config:
        if not 0 <= self.pos_open < self.pos_closed <= 255:
            raise StackgraspError(f"gripper: need 0 <= pos_open < pos_closed <= 255, got {self.pos_open}, {self.pos_closed}")
        if not self.stroke_m > 0:
            raise StackgraspError(f"gripper: stroke_m must be positive, got {self.stroke_m}")
        for name in ("speed_range_mps", "force_range_n"):
            lo, hi = getattr(self, name)
            if not 0 < lo < hi:
                raise StackgraspError(f"gripper: {name} must be (low, high) with 0 < low < high, got {(lo, hi)}")
        return self


def _scale(value: float, lo: float, hi: float) -> int:
    """``value`` in ``[lo, hi]`` (clamped) -> a register ``0..255``."""
    return int(round(255 * (min(max(value, lo), hi) - lo) / (hi - lo)))


class Robotiq2F85(Gripper):
    """The :class:`~stackgrasp.robot.interfaces.Gripper` of a 2F-85 on a UR's Robotiq URCap (module docstring).

    Args:
        client: a connected :class:`URCapClient`.
        config: ranges and waits.
        activate: run the activation sequence now (skipped when ``STA`` already reads 3).
    """

    def __init__(self, client: URCapClient, config: Robotiq2F85Config | None = None, activate: bool = True):
        self.client = client
        self.config = (config or Robotiq2F85Config()).validate()
        if activate:
            self.activate()

    @classmethod
    def connect(cls, host: str, port: int = URCAP_PORT, timeout: float = 2.0, config: Robotiq2F85Config | None = None) -> Robotiq2F85:
        return cls(URCapClient(host, port, timeout), config)

    # -- conversions ------------------------------------------------------------------

    def width_to_pos(self, width_m: float) -> int:
        c = self.config
        w = min(max(float(width_m), 0.0), c.stroke_m)
        return int(round(c.pos_closed - (c.pos_closed - c.pos_open) * w / c.stroke_m))

    def pos_to_width(self, pos: int) -> float:
        c = self.config
        p = min(max(int(pos), c.pos_open), c.pos_closed)
        return c.stroke_m * (c.pos_closed - p) / (c.pos_closed - c.pos_open)

    # -- protocol steps -------------------------------------------------------------------

    def _wait(self, what: str, done, timeout: float) -> int:
        t_end = time.monotonic() + timeout
        while True:
            self._check_fault()
            value = done()
            if value is not None:
                return value
            if time.monotonic() > t_end:
                raise RobotError(f"Robotiq 2F-85: {what} not done within {timeout:g} s")
            time.sleep(self.config.poll_s)

    def _check_fault(self) -> None:
        flt = self.client.get("FLT")
        if flt != 0:
            raise RobotError(f"Robotiq 2F-85 fault FLT {flt:02d} (see the gripper's manual; reset by re-activating)")

    def activate(self) -> None:
        """The activation sequence (module docstring); a no-op when already active."""
        if self.client.get("STA") == STA_ACTIVE:
            return
        self.client.set(ACT=0)
        self.client.set(ATR=0)
        self._wait("reset (STA 0)", lambda: 0 if self.client.get("STA") == STA_RESET else None, self.config.activation_timeout_s)
        self.client.set(ACT=1)
        self._wait("activation (STA 3)", lambda: 0 if self.client.get("STA") == STA_ACTIVE else None, self.config.activation_timeout_s)

    def move(self, pos: int, speed_mps: float | None = None, force_n: float | None = None) -> tuple[int, int]:
        """Go to register ``pos`` and wait until the fingers stop; returns ``(POS, OBJ)``."""
        c = self.config
        pos = int(min(max(pos, 0), 255))
        spe = _scale(c.default_speed_mps if speed_mps is None else speed_mps, *c.speed_range_mps)
        frc = _scale(c.default_force_n if force_n is None else force_n, *c.force_range_n)
        self.client.set(POS=pos, SPE=spe, FOR=frc, GTO=1)
        self._wait(f"position request {pos} (PRE)", lambda: 0 if self.client.get("PRE") == pos else None, c.move_timeout_s)
        obj = self._wait(f"motion to {pos} (OBJ != 0)", lambda: (o if (o := self.client.get("OBJ")) != OBJ_MOVING else None),
                         c.move_timeout_s)
        return self.client.get("POS"), obj

    # -- Gripper ----------------------------------------------------------------------------

    @property
    def stroke(self) -> float:
        return self.config.stroke_m

    def open(self, width: float | None = None) -> float:
        pos, _ = self.move(self.width_to_pos(self.config.stroke_m if width is None else width))
        return self.pos_to_width(pos)

    def close(self, force: float | None = None) -> float:
        pos, _ = self.move(255, force_n=force)
        return self.pos_to_width(pos)

    def width(self) -> float:
        return self.pos_to_width(self.client.get("POS"))

    def holding(self) -> bool:
        return self.client.get("OBJ") == OBJ_CLOSING
