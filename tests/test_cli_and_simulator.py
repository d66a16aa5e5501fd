"""The CLI end to end, and the simulator's promises (deterministic, same bore across runs)."""
import json

import numpy as np
import pyarrow.parquet as pq
import pytest
from typer.testing import CliRunner

from pipelines.cli import app
from sensors.runformat import read_run
from sensors.simulator import ScanConfig, simulate_run

pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


def cli(*args):
    return CliRunner().invoke(app, [str(a) for a in args])


def test_help_is_there_for_every_command():
    r = cli("--help")
    assert r.exit_code == 0
    commands = ("simulate", "ingest", "refresh", "demo", "query", "runs", "report", "repeatability", "attitude",
                "calibrate", "simulate-trolley", "extract", "acquire", "bench")
    for cmd in commands:
        assert cmd in r.stdout
        h = cli(cmd, "--help")
        assert h.exit_code == 0 and len(h.stdout.split("Options")[0]) > 60, cmd  # a description, not only usage
    for cmd in ("accuracy", "registration", "ingest", "extraction", "trolley", "fleet"):
        h = cli("bench", cmd, "--help")
        assert h.exit_code == 0 and "Options" in h.stdout, cmd
    assert "--ingest" in cli("acquire", "--help").stdout and "--shots" in cli("demo", "--help").stdout


def _bore(*args, **kw):
    """``python -m pipelines.cli ARGS`` in a fresh process, on this checkout."""
    import os
    import subprocess
    import sys
    from pathlib import Path

    root = Path(__file__).resolve().parents[1]
    env = {**os.environ, "PYTHONPATH": str(root), **kw.pop("env", {})}
    return subprocess.run([sys.executable, *args], capture_output=True, text=True, cwd=root, env=env, **kw)


def test_python_m_pipelines_cli_and_fast_help():
    """``python -m pipelines.cli`` is the same CLI, and ``--help`` imports no heavy library."""
    code = ("import sys; from pipelines.cli import app; "
            "heavy = sorted(m for m in ('numpy', 'pyarrow', 'duckdb', 'numba', 'sqlalchemy', 'dagster') if m in sys.modules); "
            "print(heavy)")
    r = _bore("-c", code)
    assert r.stdout.strip() == "[]", r.stdout + r.stderr
    r = _bore("-m", "pipelines.cli", "--help")
    assert r.returncode == 0 and "bench" in r.stdout


def test_errors_are_one_line_with_exit_codes(tmp_path):
    """main(): a BoreError is exit 2, never a traceback."""
    from storage.store import Store

    Store(tmp_path / "s")  # an empty store (a missing one is refused: tests/test_cli_conventions.py)
    r = _bore("-m", "pipelines.cli", "query", "--store", str(tmp_path / "s"), "SELECT * FROM no_such_view")
    assert r.returncode == 2 and r.stderr.startswith("error: ") and "no_such_view" in r.stderr
    assert "Traceback" not in r.stderr and len(r.stderr.strip().splitlines()) == 1


def test_simulate_ingest_query(tmp_path):
    out = tmp_path / "runs"
    r = cli("simulate", out, "--launcher", "L09", "--shots", "0,500", "--repeats", "2", "--frames", "40",
            "--points", "2000", "--seed", "3")  # enough points for the coverage check
    assert r.exit_code == 0, r.output
    names = sorted(p.name for p in out.iterdir())
    assert names == ["L09-000000-a", "L09-000000-b", "L09-000500-a", "L09-000500-b"]
    for n in names:
        assert (out / n / "DONE").exists() and (out / n / "truth" / "frames.parquet").exists()
    r = cli("ingest", out, "--store", tmp_path / "store")
    assert r.exit_code == 0, r.output
    assert "4 ingested, 0 failed" in r.stdout
    q = cli("query", "--store", tmp_path / "store", "--format", "json",
            "SELECT metric, rate_um_per_shot, n_runs FROM wear_trends WHERE region = 'upper_rail' AND metric = 'mean_um'")
    row = json.loads(q.stdout)[0]
    assert row["n_runs"] == 4 and row["rate_um_per_shot"] > 0.01


def test_bad_shots_option_is_a_clear_error(tmp_path):
    r = cli("simulate", tmp_path, "--shots", "0,abc")
    assert r.exit_code == 2 and "--shots" in r.stderr


def test_attitude_command_prints_table_1():
    r = cli("attitude", "--lift-mm", "0,3,5")
    assert r.exit_code == 0
    assert "8.0" in r.stdout and "22.2" in r.stdout


def test_demo_runs_end_to_end(tmp_path):
    r = cli("demo", "--out", tmp_path / "demo", "--frames", "30", "--shots", "0,400", "--no-dagster")
    assert r.exit_code == 0, r.output
    assert "Region summary" in r.stdout and "Wear trends" in r.stdout and "Run catalog" in r.stdout
    assert (tmp_path / "demo" / "store" / "bore.duckdb").exists()
    assert sorted(p.name for p in (tmp_path / "demo" / "runs").iterdir()) == ["L01-000000-a", "L01-000400-a"]
    assert (tmp_path / "demo" / "report-L01.html").exists()


def test_simulator_is_deterministic_and_keeps_the_launcher(launcher):
    scan = ScanConfig(n_frames=20, points_per_frame=300)
    a = simulate_run(launcher, 600, np.random.default_rng(1), scan)
    b = simulate_run(launcher, 600, np.random.default_rng(1), scan)
    c = simulate_run(launcher, 600, np.random.default_rng(2), scan)
    assert np.array_equal(a.points["x_mm"], b.points["x_mm"])
    assert not np.array_equal(a.truth.roll_rad, c.truth.roll_rad)
    # wear grows with shots, at the same places
    s = np.linspace(0, launcher.profile.perimeter_mm, 500)
    d300 = launcher.deviation_mm(s, 500.0, 300)
    d600 = launcher.deviation_mm(s, 500.0, 600)
    assert d600.max() > d300.max() > 0
    assert np.argmax(d600) == np.argmax(d300)


def test_simulated_run_follows_the_contract(small_run):
    meta = json.loads((small_run / "run.json").read_text())
    assert meta["format"] == "bore-run/1" and meta["shot_count"] == 300
    fr = pq.read_schema(small_run / "frames.parquet")
    assert str(fr.field("frame").type) == "int32"
    run = read_run(small_run)
    assert run.n_frames == 60 and not run.skipped
    assert 0.5 < run.points.counts.mean() / 600 <= 1.0  # occlusion removed a sector


def test_profile_path_in_run_json_and_config_file(tmp_path, small_run, profile):
    """run.json may name a profile elsewhere; --config settings are applied and stored with the run."""
    import shutil

    run = tmp_path / "run"
    shutil.copytree(small_run, run)
    shared = tmp_path / "profiles" / "design.json"
    shared.parent.mkdir()
    (run / "profile.json").rename(shared)
    meta = json.loads((run / "run.json").read_text())
    meta["profile"] = str(shared)
    (run / "run.json").write_text(json.dumps(meta))
    cfg = tmp_path / "cfg.json"
    # (plain "icp" is pulled 23-68 um off by the glints: the registration_consistent check refuses it)
    cfg.write_text(json.dumps({"registration": {"method": "tricp"}, "deviation": {"bin_mm": 2.0}}))
    r = cli("ingest", run, "--store", tmp_path / "s", "--config", cfg)
    assert r.exit_code == 0, r.output
    stored = next((tmp_path / "s").glob("runs/*/*/*/v=*/config.json"))
    doc = json.loads(stored.read_text())
    assert doc["config"]["registration"]["method"] == "tricp" and doc["config"]["deviation"]["bin_mm"] == 2.0
    icp = tmp_path / "icp.json"
    icp.write_text(json.dumps({"registration": {"method": "icp"}}))
    r = cli("ingest", run, "--store", tmp_path / "s2", "--config", icp)
    assert r.exit_code == 1 and "registration_consistent failed" in r.output and "frame(s)" in r.output
    q = cli("query", "--store", tmp_path / "s", "--format", "csv", "SELECT DISTINCT s_mm FROM deviation ORDER BY s_mm LIMIT 2")
    assert q.stdout.split() == ["s_mm", "1.0", "3.0"]
    bad = tmp_path / "bad.json"
    bad.write_text(json.dumps({"registration": {"overlap": 5}}))
    r = cli("ingest", run, "--store", tmp_path / "s", "--config", bad)
    assert r.exit_code == 2 and "registration.overlap" in r.stderr


def test_acquire_with_ingest_prints_the_ingest_lines(tmp_path):
    r = cli("acquire", "--trolley", "sim://?time_scale=50", "--rangefinder", "sim://", "--camera", "sim://",
            "--out", tmp_path / "raw", "--frames", "12", "--settle-s", "0", "--ingest", "--store", tmp_path / "store")
    assert r.exit_code == 0, r.output
    assert "DONE" in r.stdout and "[1/1] ingested L01-000600-a" in r.stdout
    assert "1 ingested, 0 failed" in r.stdout and "launcher L01:" in r.stdout
    q = cli("query", "--store", tmp_path / "store", "--format", "csv", "SELECT run_id, n_frames FROM runs")
    assert q.stdout.split() == ["run_id,n_frames", "L01-000600-a,12"]
