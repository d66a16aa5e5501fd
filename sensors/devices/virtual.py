"""Virtual devices speaking the real line protocol over ``socket://127.0.0.1:PORT`` (each one a
small TCP server thread), and a virtual camera rendering the virtual trolley's frames.

A :class:`VirtualWorld` holds the shared state: the trolley's motion (speed-limited, optionally on a
faster clock), and a simulated launcher run whose frame k is the bore at ``z_start_mm + k * 6 mm``;
the rangefinder and the camera read the trolley's current position from it. :class:`Faults`
injects no-answer and bad-checksum faults by request number, to test retries and failure reports.
"""
from __future__ import annotations

import socket
import threading
import time
from dataclasses import dataclass, field

import numpy as np

from ..trolley_geometry import TROLLEY
from .clients import SPEED_LIMIT_MM_S, STEP_MM
from .protocol import DeviceProtocolError, decode, encode, parse_request


@dataclass
class Faults:
    """Requests (counted from 0 over the well-formed requests a device received) that get no answer
    (``silent_at``), an answer with a wrong checksum (``corrupt_at``), or, from ``silent_after`` on,
    no answer ever again (a device that died)."""

    silent_at: set = field(default_factory=set)
    corrupt_at: set = field(default_factory=set)
    silent_after: int | None = None

    @classmethod
    def parse(cls, text: str) -> "Faults":
        """From a URL query such as ``silent_after=12&corrupt_at=3,4&silent_at=7``."""
        f = cls()
        for item in filter(None, text.split("&")):
            k, _, v = item.partition("=")
            if k == "silent_after":
                f.silent_after = int(v)
            elif k in ("silent_at", "corrupt_at"):
                getattr(f, k).update(int(x) for x in v.split(",") if x)
            else:
                raise ValueError(f"unknown fault {k!r} (expected silent_after, silent_at, corrupt_at)")
        return f


class VirtualDevice:
    """A TCP server on 127.0.0.1 answering protocol lines via :meth:`handle`; ``url`` is its
    ``socket://`` address for pyserial. Stop it with :meth:`close`."""

    kind = "device"

    def __init__(self, faults: Faults | None = None):
        self.faults = faults or Faults()
        self.n_requests = 0
        self._last = None
        self._lock = threading.Lock()
        self._srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        self._srv.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        self._srv.bind(("127.0.0.1", 0))
        self._srv.listen(4)
        self._srv.settimeout(0.1)
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._serve, name=f"virtual-{self.kind}", daemon=True)
        self._thread.start()

    @property
    def url(self) -> str:
        return f"socket://127.0.0.1:{self._srv.getsockname()[1]}"

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2.0)
        self._srv.close()

    def _serve(self) -> None:
        while not self._stop.is_set():
            try:
                conn, _ = self._srv.accept()
            except (socket.timeout, OSError):
                continue
            threading.Thread(target=self._client, args=(conn,), daemon=True).start()

    def _client(self, conn: socket.socket) -> None:
        conn.settimeout(0.1)
        buf = b""
        with conn:
            while not self._stop.is_set():
                try:
                    data = conn.recv(4096)
                except socket.timeout:
                    continue
                except OSError:
                    return
                if not data:
                    return
                buf += data
                while b"\n" in buf:
                    line, buf = buf.split(b"\n", 1)
                    out = self._answer(line + b"\n")
                    if out:
                        try:
                            conn.sendall(out)
                        except OSError:
                            return

    def _answer(self, line: bytes) -> bytes | None:
        try:
            seq, cmd, args = parse_request(decode(line))
        except DeviceProtocolError:
            return None  # garbled request: stay silent, the host retries
        with self._lock:
            n = self.n_requests
            self.n_requests += 1
            f = self.faults
            if (f.silent_after is not None and n >= f.silent_after) or n in f.silent_at:
                return None
            key = (seq, cmd, tuple(args))
            if self._last is not None and self._last[0] == key:
                text = self._last[1]  # a retry: answer again, do not execute again
            else:
                try:
                    payload = self.handle(cmd, args)
                    text = f"{seq} OK" + (f" {payload}" if payload else "")
                except _Refuse as exc:
                    text = f"{seq} ERR {exc.code} {exc.message}"
                self._last = (key, text)
        out = encode(text)
        if n in f.corrupt_at:
            out = out[:-3] + (b"00" if out[-3:-1] != b"00" else b"FF") + b"\n"
        return out

    def handle(self, cmd: str, args: list[str]) -> str:
        raise _Refuse("UNKNOWN", f"unknown command {cmd}")


class _Refuse(Exception):
    def __init__(self, code: str, message: str):
        super().__init__(message)
        self.code, self.message = code, message


def _num(args: list[str], k: int, name: str) -> float:
    try:
        v = float(args[k])
    except (IndexError, ValueError):
        raise _Refuse("BADARG", f"expected a number for {name}") from None
    if not np.isfinite(v):
        raise _Refuse("BADARG", f"{name} must be finite")
    return v


class VirtualWorld:
    """Shared state of the virtual devices. ``time_scale`` > 1 runs the motion faster than real time
    (tests); positions are mm along the bore (trolley's laser plane)."""

    def __init__(self, sim=None, z_start_mm: float = TROLLEY.z_start_mm, time_scale: float = 1.0,
                 range_offset_mm: float = TROLLEY.range_offset_mm,
                 reflector_to_laser_plane_mm: float = TROLLEY.reflector_to_laser_plane_mm,
                 range_noise_mm: float = 0.0, rng: np.random.Generator | None = None):
        self.sim = sim
        self.z_start_mm = z_start_mm
        self.time_scale = float(time_scale)
        self.range_offset_mm = range_offset_mm
        self.reflector_to_laser_plane_mm = reflector_to_laser_plane_mm
        self.range_noise_mm = range_noise_mm
        self.rng = rng or np.random.default_rng(0)
        self.speed_mm_s = SPEED_LIMIT_MM_S
        self._lock = threading.Lock()
        self._from, self._to, self._t0, self._t1 = z_start_mm, z_start_mm, 0.0, 0.0

    def _now(self) -> float:
        return time.monotonic() * self.time_scale

    def position(self) -> tuple[float, bool]:
        with self._lock:
            now = self._now()
            if now >= self._t1:
                return self._to, False
            f = (now - self._t0) / (self._t1 - self._t0)
            return self._from + f * (self._to - self._from), True

    def move_to(self, z_mm: float) -> None:
        pos, _ = self.position()
        with self._lock:
            self._from, self._to = pos, float(z_mm)
            self._t0 = self._now()
            self._t1 = self._t0 + abs(self._to - pos) / self.speed_mm_s

    def stop(self) -> None:
        pos, _ = self.position()
        with self._lock:
            self._from = self._to = pos
            self._t1 = self._t0 = self._now()


class VirtualTrolleyController(VirtualDevice):
    kind = "trolley"

    def __init__(self, world: VirtualWorld, faults: Faults | None = None):
        self.world = world
        super().__init__(faults)

    def handle(self, cmd, args):
        w = self.world
        if cmd == "STATUS":
            pos, moving = w.position()
            return f"pos_mm={pos:.4f} moving={int(moving)} speed_mm_s={w.speed_mm_s:.3f}"
        if cmd == "SPEED":
            v = _num(args, 0, "speed_mm_s")
            if not 0 < v <= SPEED_LIMIT_MM_S:
                raise _Refuse("LIMIT", f"speed must be in (0, {SPEED_LIMIT_MM_S:g}] mm/s")
            w.speed_mm_s = v
            return ""
        if cmd == "MOVE":
            w.move_to(_num(args, 0, "z_mm"))
            return ""
        if cmd == "STEP":
            pos, moving = w.position()
            if moving:
                raise _Refuse("BUSY", "still moving")
            w.move_to(pos + STEP_MM)
            return ""
        if cmd == "STOP":
            w.stop()
            return ""
        return super().handle(cmd, args)


class VirtualRangefinder(VirtualDevice):
    kind = "rangefinder"

    def __init__(self, world: VirtualWorld, faults: Faults | None = None):
        self.world = world
        super().__init__(faults)

    def handle(self, cmd, args):
        if cmd == "RANGE":
            w = self.world
            z, _ = w.position()
            d = z - w.range_offset_mm - w.reflector_to_laser_plane_mm + w.rng.normal(0, w.range_noise_mm) \
                if w.range_noise_mm else z - w.range_offset_mm - w.reflector_to_laser_plane_mm
            return f"distance_mm={d:.4f}"
        return super().handle(cmd, args)


class VirtualTurntable(VirtualDevice):
    """Two axes: azimuth [-180, 180] deg, elevation [-30, 30] deg; moves are instantaneous."""

    kind = "turntable"

    def __init__(self, faults: Faults | None = None):
        self.az, self.el = 0.0, 0.0
        super().__init__(faults)

    def handle(self, cmd, args):
        if cmd == "ROT":
            az, el = _num(args, 0, "az_deg"), _num(args, 1, "el_deg")
            if not (-180 <= az <= 180 and -30 <= el <= 30):
                raise _Refuse("LIMIT", "az_deg must be in [-180, 180] and el_deg in [-30, 30]")
            self.az, self.el = az, el
            return ""
        if cmd == "POS":
            return f"az_deg={self.az:.5f} el_deg={self.el:.5f}"
        if cmd == "HOME":
            self.az = self.el = 0.0
            return ""
        return super().handle(cmd, args)


class VirtualCamera:
    """Renders the frame the trolley's camera would see at the world's current position: frame
    ``k = round((z - z_start) / step)`` of the world's simulated run (its truth is the frame's)."""

    def __init__(self, world: VirtualWorld, camera, cfg=None, rng: np.random.Generator | None = None):
        from sensors.render import RenderConfig

        self.world, self.camera = world, camera
        self.cfg = cfg or RenderConfig()
        self.rng = rng or np.random.default_rng(1)
        self.occlusion_deg = float(self.rng.uniform(-180, 180))

    def frame_index(self) -> int:
        sim = self.world.sim
        z, _ = self.world.position()
        k = int(round((z - self.world.z_start_mm) / sim.scan.step_mm))
        return int(np.clip(k, 0, len(sim.frames["frame"]) - 1))

    def capture(self) -> np.ndarray:
        from sensors.render import render_run_frames

        k = self.frame_index()
        _, img = next(render_run_frames(self.world.sim, self.camera, self.rng, self.cfg, rows=[k]))
        return img


@dataclass
class VirtualSystem:
    """The three virtual devices and the camera, on one world."""

    world: VirtualWorld
    trolley: VirtualTrolleyController
    rangefinder: VirtualRangefinder
    turntable: VirtualTurntable
    camera: VirtualCamera

    def close(self) -> None:
        for d in (self.trolley, self.rangefinder, self.turntable):
            d.close()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


def start_virtual_system(launcher_id: str = "L01", shots: int = 600, n_frames: int = 20, seed: int = 0,
                         time_scale: float = 1.0, trolley_faults: Faults | None = None,
                         rangefinder_faults: Faults | None = None, render_cfg=None,
                         bore_length_mm: float = 2000.0) -> VirtualSystem:
    """A virtual trolley in a simulated launcher (the default profile), its frames on a 6 mm step."""
    from sensors.render import default_camera
    from sensors.runformat import default_profile_path, load_profile
    from sensors.simulator import LauncherModel, ScanConfig, simulate_run

    prof = load_profile(default_profile_path())
    model = LauncherModel.build(launcher_id, prof, seed=seed, bore_length_mm=bore_length_mm)
    scan = ScanConfig(n_frames=n_frames, points_per_frame=100, step_mm=STEP_MM, step_jitter_mm=0.0)
    sim = simulate_run(model, shots, np.random.default_rng([seed, shots]), scan)
    world = VirtualWorld(sim, scan.z_start_mm, time_scale, scan.range_offset_mm, scan.reflector_to_laser_plane_mm,
                         rng=np.random.default_rng([seed, 1]))
    return VirtualSystem(world, VirtualTrolleyController(world, trolley_faults),
                         VirtualRangefinder(world, rangefinder_faults), VirtualTurntable(),
                         VirtualCamera(world, default_camera(), render_cfg, np.random.default_rng([seed, 2])))
