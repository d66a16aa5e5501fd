"""Plausibility at the door (issue 11, item 3): what cannot be a real inspection is refused in one
line naming the file and the field, before the store is touched, and memory follows the points.

Each case is a row of the issue's table: on the code before this change each was stored and then
raised, raised ``unexpected ...``, ran out of memory, or was ingested as if fine."""
from __future__ import annotations

import hashlib
import json
import shutil
import tracemalloc

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

from sensors.simulator import ScanConfig, save_run, simulate_run
from storage.catalog import Catalog
from storage.store import Store
from tests.helpers import ingest, ingest_ok, scale_profile


pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


@pytest.fixture(scope="module")
def base_run(tmp_path_factory, launcher):
    sim = simulate_run(launcher, 300, np.random.default_rng(7), ScanConfig(n_frames=40, points_per_frame=600))
    d = tmp_path_factory.mktemp("door") / "L01-000300-a"
    save_run(sim, d)
    return d


@pytest.fixture(scope="module")
def kept_store(tmp_path_factory, base_run):
    """A store holding one good run, ``kept-run``."""
    good = tmp_path_factory.mktemp("good") / "kept"
    shutil.copytree(base_run, good)
    _set_meta(good, run_id="kept-run")
    store = Store(tmp_path_factory.mktemp("store") / "store")
    ingest_ok(good, store)
    return store


def snapshot(store) -> dict:
    """Every file of the store except the catalog (which records the refused attempt) and locks."""
    out = {}
    for p in sorted(store.root.rglob("*")):
        if p.is_file() and ".lock" not in p.name and not p.name.startswith("catalog.sqlite"):
            out[str(p.relative_to(store.root))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


def _kept_row(store) -> dict:
    [row] = [r for r in Catalog(store_root=store.root).runs() if r["run_id"] == "kept-run"]
    return row


def _set_meta(run, **kw):
    meta = json.loads((run / "run.json").read_text())
    for k, v in kw.items():
        if isinstance(v, dict) and isinstance(meta.get(k), dict):
            meta[k].update(v)
        else:
            meta[k] = v
    (run / "run.json").write_text(json.dumps(meta))


def _tables(run):
    return pq.read_table(run / "frames.parquet"), pq.read_table(run / "points.parquet")


def _keep_frames(run, n):
    fr, pt = _tables(run)
    pq.write_table(fr.slice(0, n), run / "frames.parquet")
    f = pt.column("frame").to_numpy()
    pq.write_table(pt.filter(pa.array(f < n)), run / "points.parquet")


def _set_range(run, fn):
    fr, _ = _tables(run)
    r = fn(fr.column("range_mm").to_numpy().copy())
    pq.write_table(fr.set_column(fr.schema.get_field_index("range_mm"), "range_mm", pa.array(r)),
                   run / "frames.parquet")


def _set_points(run, fn):
    _, pt = _tables(run)
    f, x, y = (pt.column(c).to_numpy().copy() for c in ("frame", "x_mm", "y_mm"))
    f, x, y = fn(f, x, y)
    pq.write_table(pa.table({"frame": pa.array(f, pa.int32()), "x_mm": pa.array(x), "y_mm": pa.array(y)}),
                   run / "points.parquet")


def _profile(run, fn):
    doc = json.loads((run / "profile.json").read_text())
    fn(doc)
    (run / "profile.json").write_text(json.dumps(doc))


def _self_intersecting(doc):
    left = doc["segments"][1]  # the left insulator, replaced by two lines through a point right of the bore
    a, b = left["start"], left["end"]
    doc["segments"][1:2] = [{"type": "line", "region": "left_insulator", "start": a, "end": [40.0, 0.0]},
                            {"type": "line", "region": "left_insulator", "start": [40.0, 0.0], "end": b}]


def _insert_arc(radius_mm, sweep_deg):
    """An arc inserted at the end of segment 0 that keeps the contour closed: of ``radius_mm``,
    centred ``radius_mm`` to the left of the junction, sweeping ``sweep_deg`` from 0 degrees."""
    def fn(doc):
        s0 = doc["segments"][0]
        th = np.deg2rad(s0["end_deg"])
        jx, jy = s0["center"][0] + s0["radius"] * np.cos(th), s0["center"][1] + s0["radius"] * np.sin(th)
        doc["segments"].insert(1, {"type": "arc", "region": "fillet", "center": [jx - radius_mm, jy],
                                   "radius": radius_mm, "start_deg": 0.0, "end_deg": sweep_deg})
    return fn


def _nested(depth):
    def fn(run):
        text = (run / "run.json").read_text()
        (run / "run.json").write_text(text.rstrip()[:-1] + ', "campaign_notes": ' + "[" * depth + "]" * depth + "}")
    return fn


def _flip_data_pages(run):
    """Flip the exponent bits of 20 x_mm values inside the data pages of an uncompressed, unchecksummed
    points.parquet (what another writer may produce): values up to ~1e20 mm that decode cleanly."""
    _, pt = _tables(run)
    pq.write_table(pt.cast(pa.schema([("frame", pa.int32()), ("x_mm", pa.float64()), ("y_mm", pa.float64())])),
                   run / "points.parquet", compression="none", use_dictionary=False, write_statistics=False)
    data = bytearray((run / "points.parquet").read_bytes())
    x = pt.column("x_mm").to_numpy().astype(np.float64)
    flipped = 0
    for k in range(100, x.size, x.size // 25):
        i = bytes(data).find(np.float64(x[k]).tobytes())
        if i > 0:
            data[i + 7] ^= 0x04  # exponent + 64: x * 2**64
            flipped += 1
    assert flipped >= 10
    (run / "points.parquet").write_bytes(bytes(data))


def _flip_checksummed(run):
    """Bytes flipped in the middle of points.parquet as this project writes it (page checksums on)."""
    data = bytearray((run / "points.parquet").read_bytes())
    for i in range(len(data) // 3, len(data) // 3 + 40, 4):
        data[i] ^= 0xFF
    (run / "points.parquet").write_bytes(bytes(data))


def _big_frame(n_points):
    def fn(run):
        def grow(f, x, y):
            m = f == 7
            reps = -(-n_points // int(m.sum()))
            bx = np.tile(x[m], reps)[:n_points]
            by = np.tile(y[m], reps)[:n_points]
            keep = ~m
            return (np.concatenate([f[keep], np.full(n_points, 7)]), np.concatenate([x[keep], bx]),
                    np.concatenate([y[keep], by]))
        _set_points(run, grow)
    return fn


# case: (mutation, words the one-line reason must contain: the file, the field, what was wrong)
CASES = {
    "one frame": (lambda r: _keep_frames(r, 1), ["frames.parquet", "'frame'", "at least 3"]),
    "two frames": (lambda r: _keep_frames(r, 2), ["frames.parquet", "'frame'", "at least 3"]),
    "constant range_mm": (lambda r: _set_range(r, lambda v: np.full_like(v, 1000.0)),
                          ["frames.parquet", "'range_mm'", "must increase"]),
    "range_mm 1e300 in one frame": (lambda r: _set_range(r, lambda v: np.where(np.arange(v.size) == 5, 1e300, v)),
                                    ["frames.parquet", "'range_mm'", "frame(s) 5"]),
    "step_mm 1e-12": (lambda r: _set_meta(r, trolley={"step_mm": 1e-12}), ["run.json", "'trolley.step_mm'"]),
    "step_mm 1e308": (lambda r: _set_meta(r, trolley={"step_mm": 1e308}), ["run.json", "'trolley.step_mm'"]),
    "step_mm 100x the frames' step": (lambda r: _set_meta(r, trolley={"step_mm": 600.0}),
                                      ["run.json", "'trolley.step_mm'", "per frame"]),
    "range_offset_mm 1e300": (lambda r: _set_meta(r, range_offset_mm=1e300), ["run.json", "'range_offset_mm'"]),
    "wheelbase_mm 1e-9": (lambda r: _set_meta(r, trolley={"wheelbase_mm": 1e-9}), ["run.json", "'trolley.wheelbase_mm'"]),
    "reflector 1e300": (lambda r: _set_meta(r, trolley={"reflector_to_laser_plane_mm": 1e300}),
                        ["run.json", "'trolley.reflector_to_laser_plane_mm'"]),
    "profile scaled by 1e6": (lambda r: _profile(r, scale_profile(1e6)), ["profile.json", "field 'segments"]),
    "profile 10x too small": (lambda r: _profile(r, scale_profile(0.1)), ["profile.json", "'segments'", "scale"]),
    "profile 1000x too small": (lambda r: _profile(r, scale_profile(1e-3)), ["profile.json", "'segments'"]),
    "profile /dev/zero": (lambda r: _set_meta(r, profile="/dev/zero"), ["run.json", "'profile'", "/dev/zero",
                                                                        "regular file"]),
    "self-intersecting profile": (lambda r: _profile(r, _self_intersecting), ["profile.json", "'segments[", "intersects"]),
    "zero-length arc": (lambda r: _profile(r, _insert_arc(1e-7, 90.0)), ["profile.json", "'segments[1]'", "degenerate"]),
    "arc of radius 1e9 mm": (lambda r: _profile(r, _insert_arc(1e9, 5e-14)), ["profile.json", "'segments[1].radius'"]),
    "bit flips in points.parquet data pages": (_flip_data_pages, ["points.parquet", "'x_mm'", "beyond"]),
    "bytes flipped in a checksummed points.parquet": (_flip_checksummed, ["points.parquet", "unreadable"]),
    "all points at (0, 0)": (lambda r: _set_points(r, lambda f, x, y: (f, 0 * x, 0 * y)),
                             ["points.parquet", "'x_mm'", "span 0 mm"]),
    "points 1.5x the profile": (lambda r: _set_points(r, lambda f, x, y: (f, 1.5 * x, 1.5 * y)),
                                ["contour_distance", "frames 0, 1, 2"]),
    "shot_count 10**18": (lambda r: _set_meta(r, shot_count=10**18), ["run.json", "'shot_count'", "10,000,000"]),
    "shot_count 2**63": (lambda r: _set_meta(r, shot_count=2**63), ["run.json", "'shot_count'", "10,000,000"]),
    "300-character run_id": (lambda r: _set_meta(r, run_id="R" * 300),
                             ["run.json", "'run_id'", "expected at most 64 characters, got 300"]),
    "launcher_id with a NUL": (lambda r: _set_meta(r, launcher_id="L\x0001"), ["run.json", "'launcher_id'", "control"]),
    "deeply nested run.json": (_nested(100_000), ["run.json", "nested too deeply"]),
    "run.json nested 40 deep": (_nested(40), ["run.json", "nested too deeply"]),
    "60,636-point frame": (_big_frame(60_636), ["points.parquet", "'frame'", "60,636 points", "at most 20,000"]),
}


@pytest.mark.parametrize("case", list(CASES))
def test_implausible_run_is_refused_before_the_store(case, tmp_path, base_run, kept_store):
    mutate, words = CASES[case]
    run = tmp_path / "bad" / base_run.name
    shutil.copytree(base_run, run)
    mutate(run)
    before, row = snapshot(kept_store), _kept_row(kept_store)
    report = ingest(run, kept_store)
    assert not report.ok, f"{case}: ingested"
    reason = report.reason
    assert "\n" not in reason and not reason.startswith(("unexpected", "interrupted")) and report.traceback is None, reason
    for w in words:
        assert w in reason, (w, reason)
    assert snapshot(kept_store) == before
    assert _kept_row(kept_store) == row
    assert kept_store.query("SELECT run_id FROM runs").column(0).to_pylist() == ["kept-run"]


def test_big_frame_among_many_memory_follows_the_points(tmp_path, launcher):
    """One 15,000-point frame among 600 frames of ~600 points: padding every frame to the largest
    would take 600 x 15,000 x 17 B = 150 MB; packed, the run's points take ~6 MB, and the peak of
    reading, registering and gridding stays within a few times that."""
    from pipelines import processing
    from pipelines.config import PipelineConfig
    from sensors.runformat import read_run

    sim = simulate_run(launcher, 300, np.random.default_rng(8), ScanConfig(n_frames=600, points_per_frame=600))
    run_dir = tmp_path / "L01-000300-a"
    save_run(sim, run_dir)
    _big_frame(15_000)(run_dir)
    config = PipelineConfig()
    processing.process_run(read_run(run_dir), config)  # compile the kernels outside the measurement
    tracemalloc.start()
    try:
        run = read_run(run_dir)
        results = processing.process_run(run, config)
        _, peak = tracemalloc.get_traced_memory()
    finally:
        tracemalloc.stop()
    n_points = int(run.points.counts.sum())
    assert run.points.counts.max() == 15_000 and n_points < 400_000
    assert results.registration.registered.mean() > 0.99
    assert peak < 60e6, f"peak {peak / 1e6:.0f} MB for {n_points} points"


def test_refused_ids_fall_back_to_the_folder_name(tmp_path, base_run):
    """A run.json whose run_id is no valid id is recorded under the folder name, not the bad id."""
    from sensors.runformat import peek_run_id

    run = tmp_path / "folder-name"
    shutil.copytree(base_run, run)
    _set_meta(run, run_id="R" * 300)
    assert peek_run_id(run) == "folder-name"


def test_packed_and_padded_frames_give_the_same_results(launcher):
    """Registration and the deviation grid of a run with one large frame: packed (processed in
    blocks padded to their own largest frame) and padded to the largest give identical numbers."""
    from analytics.deviation import deviation_grid
    from analytics.frames import PaddedFrames, RaggedFrames, block_bounds, frames_from_columns
    from analytics.registration import register_frames

    sim = simulate_run(launcher, 300, np.random.default_rng(9), ScanConfig(n_frames=50, points_per_frame=400))
    f, x, y = (np.asarray(sim.points[c]) for c in ("frame", "x_mm", "y_mm"))
    big = np.flatnonzero(f == 20)
    f, x, y = (np.concatenate([a, np.repeat(a[big], 40)]) for a in (f, x, y))
    packed = frames_from_columns(f, x, y, 50)
    padded = packed.padded()
    assert isinstance(packed, RaggedFrames) and isinstance(padded, PaddedFrames)
    blocks = block_bounds(packed.counts, 1024)
    assert len(blocks) >= 2
    cells = [(b - a) * packed.counts[a:b].max() for a, b in blocks]
    assert max(cells) <= max(2 * packed.counts.sum(), 1 << 16)
    ra, rb = register_frames(packed, launcher.profile), register_frames(padded, launcher.profile)
    np.testing.assert_array_equal(ra.roll_rad, rb.roll_rad)
    np.testing.assert_array_equal(ra.t_mm, rb.t_mm)
    ga, gb = deviation_grid(packed, ra, launcher.profile), deviation_grid(padded, rb, launcher.profile)
    np.testing.assert_array_equal(ga.frame_pos, gb.frame_pos)
    np.testing.assert_array_equal(ga.deviation_um, gb.deviation_um)
    xa, fa = packed.flat()
    xb, fb = padded.flat()
    np.testing.assert_array_equal(xa, xb)
    np.testing.assert_array_equal(fa, fb)
    np.testing.assert_array_equal(packed.xy[packed.mask], xb)
