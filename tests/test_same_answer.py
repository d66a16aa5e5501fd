"""Issue 19 items 1 and 3: the same run, config and software give bit-identical datasets whichever
process computed them, whatever that process did before, under any ``PYTHONHASHSEED``, with one or
two numba threads, with kernels compiled in the process or loaded from numba's cache, through
``bore ingest``, the service in process, the stages as the Dagster code location and a Celery worker
run them, and Dagster in process. Tables are compared (``tests.helpers.assert_same_datasets``), not
file bytes (which carry write times). The cause found and removed: docs/determinism.md."""
from __future__ import annotations

import ast
import os
import pickle
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from analytics.limits import MaintenanceLimits
from pipelines import checks, processing, service
from pipelines.checks import CheckThresholds
from pipelines.config import PipelineConfig
from sensors.runformat import run_id_for
from sensors.simulator import LauncherModel, ScanConfig, default_foreign_body, save_run, simulate_run
from storage.store import Store
from tests.helpers import assert_same_datasets, catalog_for, ingest

ROOT = Path(__file__).resolve().parents[1]
KERNELS = ROOT / "analytics" / "_kernels"
#: above analytics._kernels.PARALLEL_MIN_FRAMES (64): the parallel kernels run, not their serial twins
PARALLEL_FRAMES = 70


def bore_ingest(paths, store_dir: Path, *, refresh: bool = True, env: dict | None = None) -> None:
    """``bore ingest`` of ``paths`` in a fresh process of its own (this checkout, no BORE_* settings)."""
    e = {k: v for k, v in os.environ.items() if not k.startswith(("BORE_", "NUMBA_", "PYTHONHASHSEED"))}
    e.update(PYTHONPATH=str(ROOT), **(env or {}))
    cmd = [sys.executable, "-m", "pipelines.cli", "ingest", *map(str, paths), "--store", str(store_dir)]
    r = subprocess.run(cmd + ([] if refresh else ["--no-refresh"]), env=e, capture_output=True, text=True,
                       timeout=900)
    assert r.returncode == 0, r.stdout[-2000:] + r.stderr[-3000:]


def _run(root: Path, model: LauncherModel, shots: int, frames: int, points: int = 1000, seed: int = 0,
         body: bool = False) -> Path:
    scan = ScanConfig(n_frames=frames, points_per_frame=points)
    sim = simulate_run(model, shots, np.random.default_rng([seed, shots, frames]), scan,
                       foreign_body=default_foreign_body(model, scan) if body else None)
    return save_run(sim, root / run_id_for(model.launcher_id, shots, 0))


# ---------------------------------------------------------------------------- the kernels' source
def _prange_reductions(tree: ast.AST) -> list[str]:
    """``x += ...`` on a name inside a ``prange`` loop that the loop body does not assign first: a
    reduction across frames, whose order (and so whose bits) depends on the thread count."""
    found = []
    for loop in ast.walk(tree):
        if not (isinstance(loop, ast.For) and isinstance(loop.iter, ast.Call)
                and getattr(loop.iter.func, "attr", getattr(loop.iter.func, "id", "")) == "prange"):
            continue
        assigned = set()
        for node in ast.walk(ast.Module(body=loop.body, type_ignores=[])):
            if isinstance(node, ast.Assign):
                assigned |= {t.id for t in ast.walk(ast.Module(body=[ast.Expr(t) for t in node.targets], type_ignores=[]))
                             if isinstance(t, ast.Name)}
            elif isinstance(node, (ast.For, ast.AnnAssign)) and isinstance(node.target, ast.Name):
                assigned.add(node.target.id)
        for node in ast.walk(ast.Module(body=loop.body, type_ignores=[])):
            if isinstance(node, ast.AugAssign) and isinstance(node.target, ast.Name) and node.target.id not in assigned:
                found.append(f"line {node.lineno}: {node.target.id}")
    return found


def test_no_kernel_has_fast_math_or_a_reduction_across_frames():
    files = sorted(KERNELS.glob("*.py"))
    assert len(files) >= 6
    for f in files:
        tree = ast.parse(f.read_text())
        fast = [n.lineno for n in ast.walk(tree) if isinstance(n, ast.keyword) and n.arg == "fastmath"]
        assert not fast, f"{f.name}: fastmath at line(s) {fast} (analytics/_kernels/jit.py says why not)"
        assert not _prange_reductions(tree), (f.name, _prange_reductions(tree))
    # the check finds what it looks for
    probe = ast.parse("def k(x):\n    t = 0.0\n    for f in nb.prange(3):\n        u = 1.0\n        u += x[f]\n"
                      "        t += x[f]\n    return t\n")
    assert _prange_reductions(probe) == ["line 6: t"]


# ---------------------------------------------------------------------------- hash seeds, threads, cache
@pytest.fixture(scope="module")
def one_run(tmp_path_factory, profile):
    model = LauncherModel.build("H01", profile, seed=3, bore_length_mm=2000.0)
    root = tmp_path_factory.mktemp("same-run")
    return _run(root / "runs", model, 900, PARALLEL_FRAMES, body=True)


@pytest.fixture(scope="module")
def reference(tmp_path_factory, one_run):
    out = tmp_path_factory.mktemp("reference") / "store"
    bore_ingest([one_run], out, env={"PYTHONHASHSEED": "0", "NUMBA_NUM_THREADS": "2"})
    return Store(out)


@pytest.mark.slow
def test_one_run_is_bit_identical_under_any_hash_seed_and_thread_count(tmp_path, one_run, reference):
    """``bore ingest`` under PYTHONHASHSEED 0 and 4242 with 1 and 2 numba threads, with the kernels
    compiled in the process (an empty numba cache) instead of loaded from the cache, and the service
    in this pytest process: every dataset, per-run and fleet, bit for bit."""
    assert reference.query("SELECT n_event_cells FROM runs").column(0)[0].as_py() > 0  # a run with an event
    variants = [{"PYTHONHASHSEED": "4242", "NUMBA_NUM_THREADS": "2"}, {"PYTHONHASHSEED": "0", "NUMBA_NUM_THREADS": "1"},
                {"PYTHONHASHSEED": "4242", "NUMBA_NUM_THREADS": "1"},
                {"PYTHONHASHSEED": "7", "NUMBA_NUM_THREADS": "2", "NUMBA_CACHE_DIR": str(tmp_path / "empty-cache")}]
    for i, env in enumerate(variants):
        bore_ingest([one_run], tmp_path / f"s{i}", env=env)
        assert_same_datasets(Store(tmp_path / f"s{i}"), reference, fleet=True)
    here = Store(tmp_path / "in-process")
    assert ingest(one_run, here).ok
    assert_same_datasets(here, reference, fleet=True)


@pytest.mark.dagster
@pytest.mark.slow
def test_dagster_in_process_gives_the_same_datasets(tmp_path, one_run, reference):
    from pipelines.dagster.in_process import run_inbox_in_process

    inbox = tmp_path / "inbox"
    inbox.mkdir()
    shutil.copytree(one_run, inbox / one_run.name)
    lines = list(run_inbox_in_process(inbox, tmp_path / "store", tmp_path / "home"))
    assert any("ingested" in ln for ln in lines) and not any("FAILED" in ln for ln in lines), lines
    assert_same_datasets(Store(tmp_path / "store"), reference, fleet=True)


@pytest.mark.slow
def test_alerts_are_placed_at_the_same_cell_by_sql_and_by_the_refresh(reference):
    """``locate.locate_alerts`` (SQL, ties to the first cell in (frame, bin) order) puts a region's
    alert where the refresh puts it (``locate_alerts_with`` over the carry's first-of-equal extremes)."""
    from pipelines.fleet_quality import _extremes
    from pipelines.locate import locate_alerts, locate_alerts_with

    run_id = reference.query("SELECT run_id FROM runs").column(0)[0].as_py()
    regions = reference.query("SELECT DISTINCT region FROM deviation ORDER BY 1").column(0).to_pylist()
    rows = [{"run_id": run_id, "region": g, "metric": m} for g in regions for m in ("max_um", "min_um", "p99_um")]
    table = reference.read_run_table(run_id, "deviation", ["frame", "z_mm", "s_mm", "region", "deviation_um"])
    by_sql = locate_alerts(reference, rows)
    by_carry = locate_alerts_with(rows, {run_id: _extremes(table)}, {})
    assert by_sql == by_carry and all(r["frame"] is not None for r in by_sql)


# ---------------------------------------------------------------------------- a process that did other work
def _the_suites_kinds_of_work(base: Path, launcher, profile, convex_profile) -> None:
    """What the other test files do in the pytest process: simulate, ingest with other stage
    settings and other profiles, a failing run, refresh, report, export."""
    from pipelines.export import export_run
    from pipelines.report import write_report
    from sensors.campaign import simulate_campaign
    from tests.helpers import scale_profile
    import json

    runs = simulate_campaign(base / "campaign", launcher_id="W01", shots=(0, 400), scan=ScanConfig(n_frames=40),
                             seed=5, foreign_body="last")
    convex = LauncherModel.build("W02", convex_profile, seed=2, bore_length_mm=2000.0)
    runs.append(_run(base / "campaign", convex, 200, 30, points=1500))
    for k, cfg in enumerate([PipelineConfig(),
                             PipelineConfig.from_dict({"registration": {"engine": "numpy", "refine": "none"},
                                                       "deviation": {"engine": "numpy", "bin_mm": 2.0}}),
                             PipelineConfig.from_dict({"registration": {"method": "tricp", "wear_terms": 2},
                                                       "events": {"min_um": 500.0, "window_frames": 5}})]):
        store = Store(base / f"other-{k}")
        batch = service.ingest_runs(runs, store, catalog_for(store), cfg)
        assert batch.n_ingested == len(runs), [r.reason for r in batch.runs]
    store = Store(base / "other-0")
    # a failing run: its profile scaled by 2 (points no longer fit it)
    bad = _run(base / "bad", launcher, 300, 20, points=600)
    doc = json.loads((bad / "profile.json").read_text())
    scale_profile(2.0)(doc)
    (bad / "profile.json").write_text(json.dumps(doc))
    assert not ingest(bad, store).ok
    service.refresh_fleet(store, ["W01", "W02"], MaintenanceLimits())
    write_report(store, "W01", base / "report.html")
    run_id = store.query("SELECT run_id FROM runs ORDER BY run_id LIMIT 1").column(0)[0].as_py()
    export_run(store, run_id, base / "mesh.ply", mesh="ply")
    export_run(store, run_id, base / "points.ply", points="ply", run_dir=runs[0])
    # the session fixtures the other files share, as they use them
    simulate_run(launcher, 600, np.random.default_rng(600), ScanConfig(n_frames=30, points_per_frame=600))
    profile.closest(np.array([[0.0, 0.0], [10.0, 5.0]]))


@pytest.mark.slow
def test_an_ingest_after_the_suites_kinds_of_work_equals_a_fresh_process(tmp_path, launcher, profile, convex_profile):
    """The disagreement of issue 11 (an in-process ingest after the whole suite gave other region
    summaries than its own stored cells): here the process first does the suite's kinds of work, then
    ingests five runs of the session ``launcher`` (as test_parallel_ingest does) and one at
    PARALLEL_FRAMES, and every dataset must equal a fresh ``bore ingest``'s."""
    _the_suites_kinds_of_work(tmp_path / "work", launcher, profile, convex_profile)
    paths = [_run(tmp_path / "runs", launcher, s, 60, points=600, seed=s) for s in (100, 200, 300, 400)]
    paths.append(_run(tmp_path / "runs", launcher, 500, PARALLEL_FRAMES, points=600))
    here = Store(tmp_path / "in-process")
    batch = service.ingest_runs(paths, here, catalog_for(here))
    assert batch.n_ingested == len(paths)
    bore_ingest(paths, tmp_path / "fresh")
    assert_same_datasets(here, Store(tmp_path / "fresh"), fleet=True)
    # and each stored region summary is its own stored usable cells' (what issue 11 saw fail)
    rows = here.query("SELECT s.run_id, s.region, s.mean_um, s.min_um, s.n_cells, avg(d.deviation_um) AS m, "
                      "min(d.deviation_um) AS lo, count(*) AS n FROM region_summary s JOIN deviation d "
                      "USING (run_id, region) WHERE d.trusted AND NOT d.event GROUP BY ALL").to_pylist()
    assert rows and all(r["n"] == r["n_cells"] and abs(r["m"] - r["mean_um"]) < 1e-3
                        and abs(r["lo"] - r["min_um"]) < 1e-3 for r in rows), rows


# ---------------------------------------------------------------------------- a long-lived worker
def worker_ingest(path: Path, store, catalog, config: PipelineConfig = PipelineConfig(),
                  thresholds: CheckThresholds = CheckThresholds()):
    """One run through the stages as the per-run assets run them (pipelines/dagster/run_assets.py:
    ``service.begin`` + ``validate``, ``processing`` stage by stage with ``service.apply_checks``
    after each checked one, ``service.store_run``), each stage's output pickled and unpickled as
    Dagster's IO manager passes it on (in the code location's process or a Celery worker's)."""
    def io(x):
        return pickle.loads(pickle.dumps(x))

    def checked(stage, **inputs):
        assert service.apply_checks(catalog, run_id, checks.run_checks(stage, thresholds=thresholds, **inputs)) is None

    t0 = time.perf_counter()
    run_id = service.begin(catalog, path, config, "dagster")
    run = io(service.validate(path, config))
    service.check_launcher(store, run, source=path)
    checked("validated_run", run=run)
    reg = io(processing.register_run(run, config))
    checked("registered_poses", run=run, registration=reg)
    grid = io(processing.grid_run(run, reg, config))
    checked("deviation_grid", grid=grid, run=run)
    st, warnings = io(processing.straightness_run(run, reg, config))
    checked("straightness", run=run)
    summary = io(processing.summarise_run(io(grid)))
    results = processing.finish_results(run, config, io(reg), io(grid), st, warnings, summary, {})
    return service.store_run(store, catalog, results, path, t0)


@pytest.mark.slow
def test_a_long_lived_worker_gives_each_run_what_a_fresh_process_gives(tmp_path, profile):
    """20 runs of 3 launchers, one after another in this process through the stages the Dagster code
    location and a Celery worker run, then the fleet refresh the fleet job runs; against one fresh
    ``bore ingest`` of the same runs in the reverse order (so each run there follows other runs than
    here: a result that depends on what the process did before differs)."""
    models = [LauncherModel.build(lid, profile, seed=i, bore_length_mm=2000.0) for i, lid in enumerate(("K01", "K02", "K03"))]
    frames = {"K01": 40, "K02": PARALLEL_FRAMES, "K03": 50}
    paths = []
    for i in range(20):
        m = models[i % 3]
        paths.append(_run(tmp_path / "runs", m, 150 * (i // 3) + 10 * (i % 3), frames[m.launcher_id], points=600,
                          seed=i, body=i == 7))
    store = Store(tmp_path / "worker")
    cat = catalog_for(store)
    for p in paths:
        assert worker_ingest(p, store, cat).ok
    service.refresh_fleet(store, [m.launcher_id for m in models], service.load_limits(store.root))
    bore_ingest(paths[::-1], tmp_path / "fresh")
    assert_same_datasets(store, Store(tmp_path / "fresh"), fleet=True)
