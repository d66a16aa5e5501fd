"""Host side of the serial devices (pyserial): every call has a timeout, is retried on a timeout or
a bad checksum, and then fails with a DeviceError naming the device, its port and the command.
Ports are anything ``serial.serial_for_url`` opens: ``/dev/ttyUSB0``, ``socket://host:port``,
``loop://``, a pseudo-terminal's slave name."""
from __future__ import annotations

import time
from dataclasses import dataclass

from ..trolley_geometry import TROLLEY
from .protocol import (DeviceError, DeviceProtocolError, DeviceRefused, DeviceTimeout, decode, encode,
                       parse_response)

SPEED_LIMIT_MM_S = 36.0
STEP_MM = TROLLEY.step_mm


class LineDevice:
    """One device on one port. ``timeout_s`` per attempt, ``retries`` further attempts."""

    kind = "device"

    def __init__(self, port: str, timeout_s: float = 0.5, retries: int = 2, baudrate: int = 115200):
        import serial

        self.port = port
        self.timeout_s = float(timeout_s)
        self.retries = int(retries)
        self._seq = 0
        self.retried = 0  # attempts that had to be repeated (for reports)
        try:
            self._ser = serial.serial_for_url(port, baudrate=baudrate, timeout=self.timeout_s,
                                              write_timeout=self.timeout_s)
        except (serial.SerialException, ValueError, OSError) as exc:
            raise DeviceError(f"{self.kind} on {port}: cannot open the port: {exc}") from None

    def close(self) -> None:
        try:
            self._ser.close()
        except Exception:
            pass

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def call(self, command: str, *args) -> dict:
        """Send ``command args`` and return the response's fields; retried on timeouts and bad
        checksums, DeviceTimeout / DeviceProtocolError after the last attempt, DeviceRefused on ERR."""
        import serial

        last = None
        # one sequence number for all attempts of this request: the device answers a repeated
        # (seq, request) from its cache instead of executing it again (STEP must not step twice)
        self._seq = (self._seq + 1) % 10000
        seq = self._seq
        line = encode(" ".join([str(seq), command, *[str(a) for a in args]]))
        for attempt in range(self.retries + 1):
            if attempt:
                self.retried += 1
            try:
                self._ser.reset_input_buffer()
                self._ser.write(line)
                self._ser.flush()
            except (serial.SerialException, OSError) as exc:
                last = DeviceTimeout(f"write failed: {exc}")
                continue
            deadline = time.monotonic() + self.timeout_s
            while True:
                left = deadline - time.monotonic()
                if left <= 0:
                    last = DeviceTimeout("no answer")
                    break
                self._ser.timeout = left
                try:
                    raw = self._ser.read_until(b"\n")
                except (serial.SerialException, OSError) as exc:
                    last = DeviceTimeout(f"read failed: {exc}")
                    break
                if not raw.endswith(b"\n"):
                    last = DeviceTimeout("no answer" if not raw else f"incomplete answer {raw[:40]!r}")
                    break
                try:
                    resp = parse_response(decode(raw))
                except DeviceProtocolError as exc:
                    last = exc
                    break
                if resp.seq != seq:
                    continue  # a late answer to an earlier request
                if not resp.ok:
                    raise DeviceRefused(f"{self.kind} on {self.port}: {command} refused: {resp.code} {resp.message}".rstrip())
                return resp.fields
        what = "no answer" if isinstance(last, DeviceTimeout) else str(last)
        cls = type(last) if isinstance(last, DeviceError) else DeviceError
        raise cls(f"{self.kind} on {self.port}: {what} to {command!r} after {self.retries + 1} attempt(s) "
                  f"(timeout {self.timeout_s:g} s each)")


def _float(fields: dict, key: str, who: str) -> float:
    try:
        return float(fields[key])
    except (KeyError, ValueError):
        raise DeviceProtocolError(f"{who}: answer lacks a numeric {key!r}: {fields}") from None


@dataclass(frozen=True)
class TrolleyStatus:
    pos_mm: float
    moving: bool
    speed_mm_s: float


class TrolleyClient(LineDevice):
    """The trolley controller: MOVE, STEP, STOP, STATUS, SPEED (limit 36 mm/s, step 6 mm)."""

    kind = "trolley"

    def status(self) -> TrolleyStatus:
        f = self.call("STATUS")
        return TrolleyStatus(_float(f, "pos_mm", self.kind), f.get("moving") == "1", _float(f, "speed_mm_s", self.kind))

    def set_speed(self, mm_s: float) -> None:
        if not 0 < mm_s <= SPEED_LIMIT_MM_S:
            raise DeviceRefused(f"trolley: speed {mm_s} mm/s is outside (0, {SPEED_LIMIT_MM_S}] mm/s")
        self.call("SPEED", f"{mm_s:.3f}")

    def move(self, z_mm: float) -> None:
        self.call("MOVE", f"{z_mm:.3f}")

    def step(self) -> None:
        self.call("STEP")

    def stop(self) -> None:
        self.call("STOP")

    def wait_idle(self, timeout_s: float = 30.0, poll_s: float = 0.01) -> TrolleyStatus:
        """Poll STATUS until the trolley stands still; DeviceTimeout if it still moves after ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while True:
            st = self.status()
            if not st.moving:
                return st
            if time.monotonic() > deadline:
                raise DeviceTimeout(f"trolley on {self.port}: still moving after {timeout_s:g} s (at {st.pos_mm:.3f} mm)")
            time.sleep(poll_s)


class RangefinderClient(LineDevice):
    """The dot-laser time-of-flight rangefinder: RANGE -> distance_mm."""

    kind = "rangefinder"

    def distance_mm(self) -> float:
        return _float(self.call("RANGE"), "distance_mm", self.kind)


class TurntableClient(LineDevice):
    """The two-axis turntable of the spatial positioning device: ROT az el, POS, HOME (degrees)."""

    kind = "turntable"

    def rotate(self, az_deg: float, el_deg: float) -> None:
        self.call("ROT", f"{az_deg:.5f}", f"{el_deg:.5f}")

    def position(self) -> tuple[float, float]:
        f = self.call("POS")
        return _float(f, "az_deg", self.kind), _float(f, "el_deg", self.kind)

    def home(self) -> None:
        self.call("HOME")
