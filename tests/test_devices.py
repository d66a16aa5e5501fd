"""Serial devices: the line protocol, retries, timeouts and failure reports, against the virtual
devices (socket:// URLs), and acquisition of a raw run that ingests (issue 6)."""
import time

import numpy as np
import pytest

from analytics.errors import RunFormatError
from sensors.devices.clients import (RangefinderClient, TrolleyClient, TurntableClient, SPEED_LIMIT_MM_S,
                                     STEP_MM)
from sensors.devices.protocol import (DeviceError, DeviceProtocolError, DeviceRefused, DeviceTimeout, checksum,
                                      decode, encode, parse_response)
from sensors.devices.virtual import Faults, start_virtual_system


pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


def test_line_protocol():
    line = encode("7 STEP")
    assert line == b"7 STEP*%02X\n" % checksum(b"7 STEP")
    assert decode(line) == "7 STEP"
    bad = line[:-3] + (b"00" if line[-3:-1] != b"00" else b"11") + b"\n"
    with pytest.raises(DeviceProtocolError, match="bad checksum"):
        decode(bad)
    with pytest.raises(DeviceProtocolError, match="no checksum"):
        decode(b"7 OK\n")
    r = parse_response("7 OK pos_mm=1.5 moving=0")
    assert r.seq == 7 and r.ok and r.fields == {"pos_mm": "1.5", "moving": "0"}
    r = parse_response("8 ERR LIMIT too fast")
    assert not r.ok and r.code == "LIMIT" and r.message == "too fast"


@pytest.fixture()
def system():
    s = start_virtual_system(n_frames=6, time_scale=50.0)
    yield s
    s.close()


def test_trolley_moves_in_6_mm_steps_at_most_36_mm_per_s(system):
    with TrolleyClient(system.trolley.url, timeout_s=0.3) as t, RangefinderClient(system.rangefinder.url) as r:
        st0 = t.wait_idle()
        d0 = r.distance_mm()
        t.step()
        moving = t.status()
        st1 = t.wait_idle()
        assert st1.pos_mm == pytest.approx(st0.pos_mm + STEP_MM, abs=1e-6)
        assert r.distance_mm() - d0 == pytest.approx(STEP_MM, abs=1e-6)
        assert moving.speed_mm_s <= SPEED_LIMIT_MM_S
        with pytest.raises(DeviceRefused):
            t.set_speed(40.0)  # refused by the client before it is sent
        with pytest.raises(DeviceRefused, match="LIMIT"):
            t.call("SPEED", "50")  # and by the device
        t.move(st1.pos_mm + 30.0)
        t.stop()
        assert not t.status().moving


def test_turntable(system):
    with TurntableClient(system.turntable.url) as tt:
        tt.rotate(12.5, -3.25)
        assert tt.position() == pytest.approx((12.5, -3.25))
        with pytest.raises(DeviceRefused, match="LIMIT"):
            tt.rotate(0.0, 45.0)
        tt.home()
        assert tt.position() == (0.0, 0.0)


def test_bad_checksum_and_lost_answer_are_retried(system):
    with TrolleyClient(system.trolley.url, timeout_s=0.2, retries=2) as t:
        n = system.trolley.n_requests
        system.trolley.faults.corrupt_at.add(n)
        system.trolley.faults.silent_at.add(n + 1)
        st = t.status()
        assert t.retried == 2 and st.pos_mm == pytest.approx(150.0)


def test_device_that_stops_answering_fails_in_bounded_time(system):
    system.rangefinder.faults.silent_after = 0
    with RangefinderClient(system.rangefinder.url, timeout_s=0.2, retries=2) as r:
        t0 = time.monotonic()
        with pytest.raises(DeviceTimeout, match=r"rangefinder on socket://.*no answer to 'RANGE' after 3 attempt"):
            r.distance_mm()
        assert time.monotonic() - t0 < 2.0


def test_persistent_bad_checksums_are_reported(system):
    system.trolley.faults.corrupt_at.update(range(100))
    with TrolleyClient(system.trolley.url, timeout_s=0.2, retries=1) as t:
        with pytest.raises(DeviceProtocolError, match="bad checksum .* to 'STATUS' after 2 attempt"):
            t.status()


def test_unopenable_port_is_a_clear_error():
    with pytest.raises(DeviceError, match="trolley on socket://127.0.0.1:1: cannot open the port"):
        TrolleyClient("socket://127.0.0.1:1", timeout_s=0.2)


def test_retried_step_is_not_executed_twice(system):
    with TrolleyClient(system.trolley.url, timeout_s=0.2, retries=2) as t:
        p0 = t.wait_idle().pos_mm
        system.trolley.faults.corrupt_at.add(system.trolley.n_requests)  # STEP executes, its answer is garbled
        t.step()
        assert t.retried == 1
        assert t.wait_idle().pos_mm == pytest.approx(p0 + STEP_MM)


def test_faults_from_url_query():
    f = Faults.parse("silent_after=12&corrupt_at=3,4&silent_at=7")
    assert f.silent_after == 12 and f.corrupt_at == {3, 4} and f.silent_at == {7}
    with pytest.raises(ValueError, match="unknown fault"):
        Faults.parse("explode=1")


# ---------------------------------------------------------------------------- acquisition
def _acquire(tmp_path, trolley="sim://?time_scale=50", rangefinder="sim://", frames=5, name="run"):
    from pipelines.trolley import Ports, run_acquisition

    meta = {"run_id": "L01-000600-a", "launcher_id": "L01", "shot_count": 600,
            "trolley": {"id": "T-VIRTUAL", "wheelbase_mm": 150.0, "step_mm": 6.0, "reflector_to_laser_plane_mm": 85.0},
            "range_offset_mm": 12.0}
    seen = []
    try:
        path, retried = run_acquisition(Ports(trolley, rangefinder, "sim://", "sim://"), tmp_path / name, meta,
                                        frames, 0.0, 0.2, 2, None, None, on_frame=seen.append)
    except DeviceError as exc:
        return None, exc, seen
    return path, retried, seen


def test_acquisition_against_virtual_devices_ingests(tmp_path):
    from tests.helpers import ingest, ingest_ok
    from sensors.raw import read_raw_run
    from storage.store import Store

    path, retried, seen = _acquire(tmp_path, frames=6)
    assert (path / "DONE").exists() and len(seen) == 6
    raw = read_raw_run(path)
    z = raw.range_mm + 12.0 + 85.0
    np.testing.assert_allclose(np.diff(z), STEP_MM, atol=1e-3)
    rep = ingest_ok(path, Store(tmp_path / "store"))
    assert rep.n_frames == 6 and rep.n_skipped == 0
    poses = Store(tmp_path / "store").query("SELECT z_mm, rms_um FROM poses ORDER BY frame").to_pydict()
    np.testing.assert_allclose(poses["z_mm"], 150.0 + STEP_MM * np.arange(6), atol=1e-3)
    assert max(poses["rms_um"]) < 40


def test_fault_in_the_middle_is_retried_then_recovers(tmp_path):
    path, retried, _ = _acquire(tmp_path, trolley="sim://?time_scale=50&corrupt_at=6&silent_at=9",
                                rangefinder="sim://?silent_at=2")
    assert path is not None and (path / "DONE").exists()
    assert retried == {"trolley": 2, "rangefinder": 1}


def test_dead_device_in_the_middle_leaves_no_done(tmp_path):
    from tests.helpers import ingest, ingest_ok
    from storage.store import Store

    path, exc, seen = _acquire(tmp_path, trolley="sim://?time_scale=50&silent_after=10", frames=8)
    assert path is None and isinstance(exc, DeviceTimeout)
    assert "no answer" in str(exc) and "after 3 attempt" in str(exc)
    run_dir = tmp_path / "run"
    assert 0 < len(seen) < 8
    assert not (run_dir / "DONE").exists()
    assert len(list((run_dir / "images").iterdir())) == len(seen)
    rep = ingest(run_dir, Store(tmp_path / "store"))
    assert not rep.ok and "DONE marker is missing" in rep.reason


def test_bad_checksum_every_time_in_the_middle_leaves_no_done(tmp_path):
    path, exc, seen = _acquire(tmp_path, rangefinder="sim://?corrupt_at=" + ",".join(map(str, range(3, 40))), frames=6)
    assert path is None and isinstance(exc, DeviceProtocolError) and "bad checksum" in str(exc)
    assert len(seen) == 3 and not (tmp_path / "run" / "DONE").exists()


def test_acquire_cli_reports_a_dead_device(tmp_path):
    from typer.testing import CliRunner

    from pipelines.cli import app

    res = CliRunner().invoke(app, ["acquire", "--trolley", "sim://?time_scale=50&silent_after=8", "--rangefinder", "sim://",
                                   "--camera", "sim://", "--out", str(tmp_path / "r"), "--frames", "6",
                                   "--settle-s", "0", "--timeout-s", "0.2"])
    assert res.exit_code == 1
    assert "error: trolley on sim://" in res.output and "no answer to '" in res.output and "incomplete (no DONE)" in res.output
    assert not (tmp_path / "r" / "DONE").exists()


def test_acquire_replays_a_camera_folder_with_a_calibration(tmp_path):
    """A non-virtual camera source (a folder of images) needs a calibration file; with one, the run
    records those images."""
    import shutil

    from pipelines.trolley import Ports, run_acquisition
    from analytics.errors import ConfigError

    src, _, _ = _acquire(tmp_path, frames=3, name="src")
    cam_dir = tmp_path / "camera"
    shutil.copytree(src / "images", cam_dir)
    meta = {"run_id": "L01-000600-b", "launcher_id": "L01", "shot_count": 600,
            "trolley": {"wheelbase_mm": 150.0, "step_mm": 6.0, "reflector_to_laser_plane_mm": 85.0},
            "range_offset_mm": 12.0}
    ports = Ports("sim://?time_scale=50", "sim://", str(cam_dir), None)
    path, _ = run_acquisition(ports, tmp_path / "replay", meta, 3, 0.0, 0.2, 2, src / "calibration.json", None)
    a = sorted((src / "images").iterdir())
    b = sorted((path / "images").iterdir())
    assert [p.read_bytes() for p in a] == [p.read_bytes() for p in b]
    with pytest.raises(ConfigError, match="camera source must be sim:// or a folder"):
        run_acquisition(Ports("sim://", "sim://", str(tmp_path / "nope"), None), tmp_path / "x", meta, 2, 0.0, 0.2, 0,
                        None, None)
