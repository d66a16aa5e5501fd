"""Every way a run can be untrustworthy is refused by ``bore ingest``: non-zero exit, one line naming
the file and the problem, no traceback, and the store exactly as it was."""
import hashlib
import json
import shutil

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from pipelines.cli import app


pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


def cli(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def snapshot(store):
    out = {}
    for p in sorted(store.rglob("*")):
        # the run catalog (catalog.sqlite in the store) records the failure; the data must not change
        if p.is_file() and ".lock" not in p.name and not p.name.startswith("catalog.sqlite"):
            out[str(p.relative_to(store))] = hashlib.sha256(p.read_bytes()).hexdigest()
    return out


@pytest.fixture()
def store_with_one_run(tmp_path, small_run):
    store = tmp_path / "store"
    good = tmp_path / "good" / small_run.name
    shutil.copytree(small_run, good)
    meta = json.loads((good / "run.json").read_text())
    meta["run_id"] = "kept-run"
    (good / "run.json").write_text(json.dumps(meta))
    r = cli("ingest", good, "--store", store)
    assert r.exit_code == 0, r.output
    return store


def _rewrite_table(path, fn):
    t = pq.read_table(path)
    pq.write_table(fn(t), path)


def _set_meta(run, **kw):
    meta = json.loads((run / "run.json").read_text())
    for k, v in kw.items():
        if v is None:
            meta.pop(k, None)
        else:
            meta[k] = v
    (run / "run.json").write_text(json.dumps(meta))


def _truncate(path):
    data = path.read_bytes()
    path.write_bytes(data[: len(data) // 2])


def _frame_as_float(run):
    _rewrite_table(run / "frames.parquet", lambda t: t.set_column(0, "frame", t.column("frame").cast(pa.float64())))


def _x_as_string(run):
    _rewrite_table(run / "points.parquet",
                   lambda t: t.set_column(1, "x_mm", pa.array([str(v) for v in t.column("x_mm").to_pylist()])))


def _duplicate_frames(run):
    def dup(t):
        f = t.column("frame").to_numpy().copy()
        f[3] = f[2]
        return t.set_column(0, "frame", pa.array(f, pa.int32()))
    _rewrite_table(run / "frames.parquet", dup)


def _orphan_points(run):
    def orphan(t):
        f = t.column("frame").to_numpy().copy()
        f[-10:] = 999
        return t.set_column(0, "frame", pa.array(f, pa.int32()))
    _rewrite_table(run / "points.parquet", orphan)


def _drop_spot_column(run):
    _rewrite_table(run / "frames.parquet", lambda t: t.drop_columns(["spot_x_mm"]))


def _open_profile(run):
    doc = json.loads((run / "profile.json").read_text())
    doc["segments"][1]["end"] = [-25.0, -30.0]
    (run / "profile.json").write_text(json.dumps(doc))


CASES = {
    "no DONE": (lambda r: (r / "DONE").unlink(), ["DONE", "incomplete"]),
    "wrong format": (lambda r: _set_meta(r, format="bore-run/0"), ["run.json", "'format'", "bore-run/1"]),
    "missing shot_count": (lambda r: _set_meta(r, shot_count=None), ["run.json", "'shot_count'", "missing"]),
    "negative shot_count": (lambda r: _set_meta(r, shot_count=-5), ["run.json", "'shot_count'", "non-negative"]),
    "fractional shot_count": (lambda r: _set_meta(r, shot_count=12.5), ["'shot_count'", "integer"]),
    "bad started_at": (lambda r: _set_meta(r, started_at="yesterday"), ["'started_at'", "ISO-8601"]),
    "run.json not JSON": (lambda r: (r / "run.json").write_text("{"), ["run.json", "JSON"]),
    "truncated frames": (lambda r: _truncate(r / "frames.parquet"), ["frames.parquet", "truncated"]),
    "truncated points": (lambda r: _truncate(r / "points.parquet"), ["points.parquet", "truncated"]),
    "missing points file": (lambda r: (r / "points.parquet").unlink(), ["points.parquet", "not found"]),
    "frame column float": (_frame_as_float, ["frames.parquet", "'frame'", "integer"]),
    "x_mm column string": (_x_as_string, ["points.parquet", "'x_mm'", "floating"]),
    "missing spot column": (_drop_spot_column, ["frames.parquet", "'spot_x_mm'", "missing"]),
    "duplicate frames": (_duplicate_frames, ["frames.parquet", "'frame'", "duplicate"]),
    "points of unknown frames": (_orphan_points, ["points.parquet", "'frame'", "999"]),
    "open profile": (_open_profile, ["profile.json", "segments[2].start"]),
}


@pytest.mark.parametrize("case", list(CASES))
def test_untrustworthy_run_is_refused(case, tmp_path, small_run, store_with_one_run):
    mutate, words = CASES[case]
    run = tmp_path / "bad" / small_run.name
    shutil.copytree(small_run, run)
    mutate(run)
    before = snapshot(store_with_one_run)
    r = cli("ingest", run, "--store", store_with_one_run)
    assert r.exit_code == 1
    failed = [line for line in r.stderr.splitlines() if "FAILED" in line]
    assert len(failed) == 1, r.stderr
    for w in words:
        assert w in failed[0], (w, failed[0])
    assert "Traceback" not in r.output + r.stderr
    assert snapshot(store_with_one_run) == before
    q = cli("query", "--store", store_with_one_run, "--format", "csv", "SELECT run_id FROM runs")
    assert q.stdout.split() == ["run_id", "kept-run"]
    from storage.catalog import Catalog

    rows = {r["run_id"]: r for r in Catalog(store_root=store_with_one_run).runs()}
    assert rows["kept-run"]["status"] == "ingested"
    [bad] = [r for k, r in rows.items() if k != "kept-run"]
    assert bad["status"] == "failed" and bad["reason"] and all(w in bad["reason"] for w in words[1:]), bad


def test_bad_frames_are_skipped_and_reported(tmp_path, small_run):
    run = tmp_path / "run"
    shutil.copytree(small_run, run)

    def damage(t):
        f = t.column("frame").to_numpy()
        x = t.column("x_mm").to_numpy().copy()
        keep = (f != 5) | (np.cumsum(f == 5) <= 20)      # frame 5: only 20 points left
        x[f == 9] = np.nan                               # frame 9: all NaN
        return pa.table({"frame": pa.array(f[keep], pa.int32()), "x_mm": pa.array(x[keep]),
                         "y_mm": t.column("y_mm").take(np.flatnonzero(keep))})
    _rewrite_table(run / "points.parquet", damage)
    store = tmp_path / "store"
    r = cli("ingest", run, "--store", store)
    assert r.exit_code == 0, r.output
    assert "2 frame(s) skipped" in r.stdout
    q = cli("query", "--store", store, "--format", "json",
            "SELECT frame, status FROM poses WHERE status LIKE 'skipped%' ORDER BY frame")
    rows = json.loads(q.stdout)
    assert [x["frame"] for x in rows] == [5, 9]
    assert "20 finite points" in rows[0]["status"] and "no finite points" in rows[1]["status"]
    runs = json.loads(cli("query", "--store", store, "--format", "json", "SELECT * FROM runs").stdout)
    assert runs[0]["n_frames_skipped"] == 2 and runs[0]["n_frames"] == 60


def test_one_bad_run_does_not_stop_the_others(tmp_path, small_run):
    good = tmp_path / "runs" / "good"
    bad = tmp_path / "runs" / "bad"
    shutil.copytree(small_run, good)
    shutil.copytree(small_run, bad)
    (bad / "DONE").unlink()
    _set_meta(bad, run_id="other")
    r = cli("ingest", bad, good, "--store", tmp_path / "store")
    assert r.exit_code == 1
    assert "1 ingested, 1 failed" in r.stdout
    q = cli("query", "--store", tmp_path / "store", "--format", "csv", "SELECT count(*) AS n FROM runs")
    assert q.stdout.split() == ["n", "1"]
