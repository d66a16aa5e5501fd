"""The command line's habits (issue 13, item 6): --version, clean help, stdin SQL, typos refused
without creating anything, no silent overwrite, rounded tables, 120 columns, an optional
--launcher, and progress without a flood."""
from __future__ import annotations

import io
import re
from pathlib import Path

import numpy as np
import pyarrow as pa
import pytest
import typer.main
from typer.testing import CliRunner

from pipelines.cli import app
from pipelines.cli._output import Counter, Fmt, format_table
from sensors.simulator import ScanConfig, save_run, simulate_run
from storage.store import Store
from tests.helpers import ingest_ok


pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


def cli(*args, **kw):
    return CliRunner().invoke(app, [str(a) for a in args], **kw)


def _commands(group=None, prefix=()):
    group = group or typer.main.get_command(app)
    for name, cmd in group.commands.items():
        if hasattr(cmd, "commands"):
            yield from _commands(cmd, prefix + (name,))
        else:
            yield prefix + (name,)


@pytest.fixture(scope="module")
def one_launcher(tmp_path_factory, launcher):
    """A store with two inspections of one launcher (tiny runs)."""
    root = tmp_path_factory.mktemp("conv")
    store = Store(root / "store")
    for shots in (0, 600):
        sim = simulate_run(launcher, shots, np.random.default_rng(shots), ScanConfig(n_frames=30, points_per_frame=800))
        save_run(sim, root / "runs" / f"L01-{shots:06d}-a")
        ingest_ok(root / "runs" / f"L01-{shots:06d}-a", store)
    return store


def test_version():
    r = cli("--version")
    assert r.exit_code == 0 and re.match(r"bore \d+\.\d+\.\d+ \(bore-health, Python 3\.", r.stdout)


def test_help_has_click_metavars_and_whole_summaries():
    names = list(_commands())
    assert ("export",) in names and ("bench", "ingest") in names
    for name in names:
        text = cli(*name, "--help").stdout
        for bad in ("{", "<list[", "<int range>", "<float range>", "<path>", "<str>", "<int>", "<float>"):
            assert bad not in text, (name, bad, text)
    usage = cli("ingest", "--help").stdout
    assert "ingest [OPTIONS] RUN_DIR..." in usage and "--frames" not in usage
    assert "--frames INTEGER" in cli("simulate", "--help").stdout
    assert "--format [table|csv|json]" in cli("query", "--help").stdout
    for group in ((), ("bench",)):
        listing = cli(*group, "--help").stdout.split("Commands:")[1]
        summaries = re.split(r"\n  (?=\S)", "\n" + listing.rstrip())[1:]
        assert len(summaries) >= 6
        for entry in summaries:
            text = " ".join(entry.split()[1:])
            assert text.endswith(".") and not text.endswith("..."), entry   # never cut
    assert "(eq. 14-15" not in cli("--help").stdout.split("attitude")[1].split("\n")[0]


def test_query_reads_sql_from_stdin(one_launcher):
    r = cli("query", "--store", one_launcher.root, "-", input="SELECT count(*) AS n_runs FROM runs\n")
    assert r.exit_code == 0 and re.search(r"^\s*2$", r.stdout, re.M), r.output
    r = cli("query", "--store", one_launcher.root, "-", input="")
    assert r.exit_code == 2 and "stdin was empty" in r.output


@pytest.mark.parametrize("args", [("query", "SELECT 1"), ("runs",), ("report",), ("repeatability",), ("refresh",),
                                  ("export", "L01-000000-a"), ("plan",), ("alerts",),
                                  ("alerts", "ack", "1", "--note", "x")])
def test_reading_commands_refuse_a_missing_store_and_create_nothing(tmp_path, args):
    missing = tmp_path / "typo-store"
    r = cli(*args, "--store", missing)
    assert r.exit_code == 2, r.output
    assert f"store {missing} does not exist" in r.output and "Traceback" not in r.output
    assert not missing.exists()
    (tmp_path / "plain").mkdir()
    r = cli(*args, "--store", tmp_path / "plain")
    assert r.exit_code == 2 and "is not a store" in r.output and list((tmp_path / "plain").iterdir()) == []


def test_ingest_of_a_missing_path_says_so_and_creates_nothing(tmp_path):
    r = cli("ingest", tmp_path / "nope", "--store", tmp_path / "store")
    assert r.exit_code == 2 and f"{tmp_path / 'nope'} does not exist" in r.output
    assert not (tmp_path / "store").exists()


def test_simulate_refuses_to_overwrite_without_force(tmp_path):
    args = ("simulate", tmp_path, "--shots", "0", "--frames", "2", "--points", "60")
    assert cli(*args).exit_code == 0
    before = (tmp_path / "L01-000000-a" / "run.json").stat().st_mtime_ns
    r = cli(*args)
    assert r.exit_code == 2 and "L01-000000-a exists" in r.output and "--force" in r.output
    assert (tmp_path / "L01-000000-a" / "run.json").stat().st_mtime_ns == before
    assert cli(*args, "--force").exit_code == 0


def test_table_numbers_are_rounded_to_their_unit_and_csv_keeps_them():
    t = pa.table({"deviation_um": [-5011.10009765625], "z_mm": [3999.01970001], "roll_rad": [0.001234567891],
                  "rate_um_per_shot": [0.000123456], "forecast_shot_count": [float("inf")], "duration_s": [1.23456]})
    text = format_table(t)
    for want in ("-5011.1", "3999.020", "0.001235", "0.0001235", "inf", "1.23"):
        assert want in text, (want, text)
    assert "-5011.1001" not in text and "3999.0197" not in text
    assert "-5011.10009765625" in format_table(t, Fmt.csv) and "3999.01970001" in format_table(t, Fmt.json)


def test_runs_fits_120_columns_unless_wide(one_launcher, tmp_path):
    bad = tmp_path / ("a-rather-long-folder-name-" * 3) / "L01-000900-a"
    bad.mkdir(parents=True)
    (bad / "run.json").write_text('{"format": "bore-run/1", "run_id": "L01-000900-a"}')
    cli("ingest", bad, "--store", one_launcher.root)
    r = cli("runs", "--store", one_launcher.root)
    assert r.exit_code == 0 and "failed" in r.stdout
    assert max(len(line) for line in r.stdout.splitlines()) <= 120, r.stdout
    wide = cli("runs", "--store", one_launcher.root, "--wide").stdout
    assert "the DONE marker is missing" in wide and "config_hash" in wide and "config_hash" not in r.stdout


def test_launcher_is_optional_with_one_launcher(one_launcher, tmp_path, launcher):
    r = cli("repeatability", "--store", one_launcher.root)
    assert r.exit_code == 1 and "launcher L01: no shot count has two or more" in r.output
    r = cli("report", "--store", one_launcher.root, "--out", tmp_path / "r.html")
    assert r.exit_code == 0 and (tmp_path / "r.html").exists(), r.output
    assert "report: deviation map" in r.stderr and "report: trend plots" in r.stderr   # progress, on stderr
    # a second launcher: the command asks which
    two = Store(tmp_path / "two")
    for lid in ("L01", "L02"):
        sim = simulate_run(launcher, 0, np.random.default_rng(1), ScanConfig(n_frames=20, points_per_frame=800))
        save_run(sim, tmp_path / "r" / lid)
        meta = (tmp_path / "r" / lid / "run.json")
        meta.write_text(meta.read_text().replace('"L01', f'"{lid}'))
        ingest_ok(tmp_path / "r" / lid, two, refresh=False)
    r = cli("report", "--store", two.root)
    assert r.exit_code == 2 and "the store has 2 launchers (L01, L02); name one" in r.output


def test_ingest_says_what_it_does_before_the_first_result(tmp_path, small_run):
    r = cli("ingest", small_run, "--store", tmp_path / "s")
    assert r.exit_code == 0, r.output
    assert r.stderr.splitlines()[0].startswith("ingest: ")
    assert "ingest: run 1/1" in r.stderr and "ingest: refreshing" in r.stderr


def test_progress_counter_does_not_flood():
    out = io.StringIO()
    c = Counter("extracted frames", 20, stream=out)
    for k in range(1, 21):
        c(k)
    assert out.getvalue().splitlines() == [out.getvalue().splitlines()[-1]]
    assert out.getvalue().startswith("extracted frames 20/20")


def test_extract_prints_one_line_on_fast_work(tmp_path, monkeypatch):
    import sensors.raw

    def fake_extract(raw, out, workers=2, progress=None):
        for k in range(1, 21):
            progress(k, 20)
        return Path(out)

    monkeypatch.setattr(sensors.raw, "extract_raw_run", fake_extract)
    r = cli("extract", tmp_path, tmp_path / "out")
    assert r.exit_code == 0 and len(r.stderr.splitlines()) == 1, r.stderr


def test_demo_where_to_look_prints_absolute_paths(tmp_path, monkeypatch):
    from pipelines import demo

    monkeypatch.chdir(tmp_path)
    lines = []
    store = type("S", (), {"root": (tmp_path / "store").absolute()})()
    demo._where_to_look(store, Path("runs"), Path("home"), True, lines.append)
    for line in lines[1:]:
        for word in line.split():
            word = word.split("=", 1)[-1]
            if "/" in word and not word.startswith(("http", "'", '"')):
                assert Path(word).is_absolute(), line
