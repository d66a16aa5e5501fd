"""Commands that start at once (issue 21, item 2): what each command imports, not how long it takes
(the times are ``bore bench ingest``'s, against references timed in the same run).

- ``bore --version`` loads neither typer nor anything numeric; ``bore --help`` nothing numeric;
- ``bore query`` loads neither SQLAlchemy, numba, Dagster, SciPy, pyarrow, numpy nor pydantic;
- an ingest of a run without events or changes never loads ``scipy.ndimage``;
- the lazily loaded command table says exactly what the modules register, and the plain-value
  converter (``pipelines.cli._coerce``) gives what Typer's own gives, value for value and error for error;
- ``Store.rows`` (how ``bore query`` reads) gives what ``Store.query`` gives, and prints the same.
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from pipelines.cli._output import Fmt, format_table
from sensors.simulator import ScanConfig, save_run, simulate_run
from storage.store import Store
from storage.views import VIEW_COLUMNS
from tests.helpers import ingest_ok

pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


ROOT = Path(__file__).resolve().parents[1]

#: libraries that a command which does not use them must not load
NUMERIC = ("numpy", "pyarrow", "duckdb", "scipy", "numba", "sqlalchemy", "dagster", "pydantic", "alembic", "cv2",
           "open3d", "matplotlib")


def modules_after(*argv: str, stdin: str | None = None) -> set[str]:
    """The modules (and their top-level packages) loaded by ``bore ARGV`` run to its end in a fresh
    interpreter."""
    code = ("import sys, json, atexit\n"
            "atexit.register(lambda: sys.__stderr__.write('\\nMODULES ' + json.dumps(sorted(sys.modules)) + '\\n'))\n"
            f"sys.argv = ['bore'] + {list(argv)!r}\n"
            "from pipelines.cli import main\n"
            "main()\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, cwd=ROOT, input=stdin,
                         timeout=300)
    line = [x for x in out.stderr.splitlines() if x.startswith("MODULES ")]
    assert line, (out.returncode, out.stdout[-2000:], out.stderr[-2000:])
    assert out.returncode == 0, out.stderr[-2000:]
    names = set(json.loads(line[-1][len("MODULES "):]))
    return names | {m.split(".")[0] for m in names}  # "scipy.ndimage" and "scipy" both


@pytest.fixture(scope="module")
def small_store(tmp_path_factory, launcher):
    """A store with two small runs of one launcher (no events, no changes big enough to label)."""
    root = tmp_path_factory.mktemp("startup")
    store = Store(root / "store")
    for shots in (0, 300):
        sim = simulate_run(launcher, shots, np.random.default_rng(shots), ScanConfig(n_frames=30, points_per_frame=600))
        save_run(sim, root / "runs" / f"L01-{shots:06d}-a")
        ingest_ok(root / "runs" / f"L01-{shots:06d}-a", store)
    return store


def test_version_loads_neither_typer_nor_numbers():
    loaded = modules_after("--version")
    assert "typer" not in loaded and "click" not in loaded
    assert not loaded & set(NUMERIC), loaded & set(NUMERIC)


def test_help_loads_nothing_numeric():
    loaded = modules_after("--help")
    assert not loaded & set(NUMERIC), loaded & set(NUMERIC)
    assert "pipelines.cli.bench" in loaded and "pipelines.cli.trolley" in loaded  # every command is listed


def test_query_loads_only_duckdb(small_store):
    for sql in ("SELECT count(*) AS n FROM runs", "SELECT * FROM wear_trends"):  # a fleet view: the staleness check
        loaded = modules_after("query", "--store", str(small_store.root), sql)
        assert "duckdb" in loaded
        heavy = loaded & (set(NUMERIC) - {"duckdb"})
        assert not heavy, (sql, heavy)
        for ours in ("pipelines.fleet", "pipelines.service", "storage.catalog", "pipelines.cli.ingest",
                     "pipelines.cli.bench", "analytics.events"):
            assert ours not in loaded, (sql, ours)


def test_a_query_of_an_unusual_type_still_answers(small_store):
    """A column DuckDB and Arrow give differently (INTERVAL, UUID, MAP) is read through Arrow, as before."""
    loaded = modules_after("query", "--store", str(small_store.root), "--format", "json",
                           "SELECT INTERVAL 3 DAY AS i, map([1], [2]) AS m")
    assert "pyarrow" in loaded


def test_an_ingest_without_events_never_loads_scipy_ndimage(small_store, tmp_path, launcher):
    sim = simulate_run(launcher, 600, np.random.default_rng(7), ScanConfig(n_frames=30, points_per_frame=600))
    save_run(sim, tmp_path / "L01-000600-a")
    loaded = modules_after("ingest", str(tmp_path / "L01-000600-a"), "--store", str(small_store.root))
    assert "scipy.ndimage" not in loaded
    assert "numba" in loaded and "sqlalchemy" in loaded  # it did register and record the run


def test_the_command_table_is_what_the_modules_register():
    from pipelines.cli._app import COMMANDS, module_commands

    seen = {}
    for module in dict.fromkeys(COMMANDS.values()):
        for name in module_commands(module):
            seen[name] = module
    assert seen == COMMANDS


def _samples(descriptor, tmp_path):
    import enum

    kind = descriptor.annotation
    if descriptor.is_list:
        return [("a", "b"), ["x"], "one", ()]
    if kind is str:
        return ["abc", "", "ü", "-"]
    if kind is bool:
        return [True, False]
    if kind is int:
        return ["3", "-2", "007", "0", " 5", "1_000", "abc", "1.5", "", 3, 0, -1, 10**6, "26", "27"]
    if kind is float:
        return ["1.5", "-0.25", "1e3", ".5", "5.", "inf", "nan", "abc", "", 2, 2.5, 0, -1.0, "0.001"]
    if kind is Path:
        (tmp_path / "f.json").write_text("{}")
        return [str(tmp_path / "f.json"), str(tmp_path), str(tmp_path / "missing"), "rel/x", Path("p")]
    if isinstance(kind, type) and issubclass(kind, enum.Enum):
        return [m.value for m in kind] + [m for m in kind] + [str(next(iter(kind)).value).upper(), "nope"]
    return []


def _outcome(fn):
    try:
        v = fn()
        return ("ok", type(v).__name__, [str(x) for x in v] if isinstance(v, list) else str(v))
    except Exception as exc:  # both converters must fail alike: same kind, same message
        return ("error", type(exc).__name__, str(getattr(exc, "message", exc)))


def test_plain_values_convert_exactly_as_typer_does(tmp_path):
    import typer._click as click
    from typer._coercion import build_runtime_param

    from pipelines.cli import app
    from pipelines.cli._app import COMMANDS
    from pipelines.cli._coerce import PlainParam

    root = __import__("typer.main", fromlist=["get_command"]).get_command(app)
    checked = 0

    def walk(cmd, ctx):
        nonlocal checked
        for p in cmd.params:
            conv = getattr(p, "_runtime_param", None)
            if not isinstance(conv, PlainParam):
                continue
            ours = conv
            theirs = build_runtime_param(p.type_descriptor)
            for value in _samples(p.type_descriptor, tmp_path):
                a = _outcome(lambda: ours._coerce_value(value, param=p, ctx=ctx))
                b = _outcome(lambda: theirs._coerce_value(value, param=p, ctx=ctx))
                assert a == b, (cmd.name, p.name, value, a, b)
                checked += 1
        for name in getattr(cmd, "list_commands", lambda c: [])(ctx):
            sub = cmd.get_command(ctx, name)
            walk(sub, click.Context(sub, parent=ctx, info_name=name))

    walk(root, click.Context(root, info_name="bore"))
    assert checked > 300  # every command's str, int, float, Path, enum and list options
    assert set(COMMANDS) <= set(root.list_commands(click.Context(root)))


def _same(a, b) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return type(a) is type(b) and a == b


def test_rows_are_the_arrow_rows_and_print_the_same(small_store):
    sqls = [f"SELECT * FROM {name}" for name in VIEW_COLUMNS] + [
        # the aggregate's input in a stated order: DuckDB sums floats in the order its threads scan
        # the files, and two executions once differed in the last bit (9.265726198566382 / ...384)
        "SELECT * FROM fleet_status", "SELECT count(*) AS n, avg(rms_median_um ORDER BY run_id) AS a FROM runs",
        "SELECT 1.5::DECIMAL(10, 2) AS d, DATE '2026-01-02' AS day, TIME '12:00:01' AS t, 'x'::BLOB AS b, "
        "3::UTINYINT AS u, 1.25::FLOAT AS f, TIMESTAMP '2026-01-02 03:04:05' AS ts, NULL AS nothing",
        "SELECT INTERVAL 3 DAY AS i, uuid() IS NOT NULL AS u, map([1], [2]) AS m, [1, 2] AS l, {'a': 1} AS s"]
    for sql in sqls:
        rows, table = small_store.rows(sql), small_store.query(sql)
        assert rows.column_names == table.column_names, sql
        a, b = rows.to_pylist(), table.to_pylist()
        assert len(a) == len(b), sql
        for ra, rb in zip(a, b):
            assert all(_same(ra[k], rb[k]) for k in rb), (sql, ra, rb)
        for fmt in Fmt:
            assert format_table(rows, fmt) == format_table(table, fmt), (sql, fmt)
    assert small_store.rows("SELECT count(*) AS n FROM deviation").to_pylist()[0]["n"] > 0
