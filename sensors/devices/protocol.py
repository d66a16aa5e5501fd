"""The line protocol shared by the trolley controller, the rangefinder and the turntable.

See ``docs/device-protocols.md``. One request, one response, ASCII, one line each::

    request:   <seq> <COMMAND> [arg ...]*<CK>\\n
    response:  <seq> OK [key=value ...]*<CK>\\n
               <seq> ERR <code> <message>*<CK>\\n

``seq`` is a decimal request number (0-9999, chosen by the host, echoed by the device; a retried
request keeps its number, and a device that receives the same ``seq`` and request again answers it
again without executing it twice), ``CK`` two
upper-case hex digits: the XOR of every byte before the ``*`` (as in NMEA 0183). A line with a
wrong or missing checksum is ignored by the device (so the host times out and retries) and refused
by the host (so it retries). The host discards responses whose ``seq`` is not the one it waits for
(late answers to an earlier, timed-out request).
"""
from __future__ import annotations

from dataclasses import dataclass

from analytics.errors import BoreError


class DeviceError(BoreError):
    """A serial device did not answer, answered garbage, or refused a command."""


class DeviceTimeout(DeviceError):
    pass


class DeviceProtocolError(DeviceError):
    pass


class DeviceRefused(DeviceError):
    """The device answered ERR (the command is not retried)."""


def checksum(payload: bytes) -> int:
    ck = 0
    for b in payload:
        ck ^= b
    return ck


def encode(payload: str) -> bytes:
    """``payload`` -> ``payload*CK\\n`` (bytes)."""
    raw = payload.encode("ascii")
    if b"*" in raw or b"\n" in raw:
        raise ValueError(f"payload must not contain '*' or a newline: {payload!r}")
    return raw + b"*%02X\n" % checksum(raw)


def decode(line: bytes) -> str:
    """``payload*CK\\n`` -> payload; DeviceProtocolError if the line is malformed or the checksum wrong."""
    text = line.rstrip(b"\r\n")
    if b"*" not in text:
        raise DeviceProtocolError(f"malformed line (no checksum): {line[:60]!r}")
    payload, _, ck = text.rpartition(b"*")
    try:
        want = int(ck, 16)
    except ValueError:
        raise DeviceProtocolError(f"malformed checksum {ck[:8]!r}") from None
    if len(ck) != 2 or checksum(payload) != want:
        raise DeviceProtocolError(f"bad checksum (got {ck.decode('ascii', 'replace')}, "
                                  f"expected {checksum(payload):02X})")
    try:
        return payload.decode("ascii")
    except UnicodeDecodeError:
        raise DeviceProtocolError("non-ASCII bytes in the line") from None


@dataclass(frozen=True)
class Response:
    seq: int
    ok: bool
    fields: dict
    code: str = ""
    message: str = ""


def parse_response(payload: str) -> Response:
    parts = payload.split(" ")
    if len(parts) < 2 or not parts[0].isdigit() or parts[1] not in ("OK", "ERR"):
        raise DeviceProtocolError(f"malformed response {payload[:60]!r}")
    seq = int(parts[0])
    if parts[1] == "ERR":
        return Response(seq, False, {}, parts[2] if len(parts) > 2 else "", " ".join(parts[3:]))
    fields = {}
    for item in parts[2:]:
        k, sep, v = item.partition("=")
        if not sep:
            raise DeviceProtocolError(f"malformed field {item!r} in {payload[:60]!r}")
        fields[k] = v
    return Response(seq, True, fields)


def parse_request(payload: str) -> tuple[int, str, list[str]]:
    parts = payload.split(" ")
    if len(parts) < 2 or not parts[0].isdigit():
        raise DeviceProtocolError(f"malformed request {payload[:60]!r}")
    return int(parts[0]), parts[1].upper(), parts[2:]
