"""Five runs ingested at once: five Dagster runs of the multiprocess ingest job started together, each in
its own process (as a deployment's run launcher does), on one persistent instance (every step in its own process, so up to five processes want the store at the
same moment), sharing one store and one catalog (PostgreSQL when a server can be started, else
SQLite). Afterwards the store and the catalog must be exactly what five sequential ingests give:
five runs, each complete and equal, every dataset bit for bit, to a plain `bore ingest` (its own process)
and to `service.ingest_run` in this pytest process (after the rest of the suite) of the same run, no staging leftovers, and
every catalog row ``ingested`` pointing at its folder."""
from __future__ import annotations

import json
import os
import subprocess
import sys
import uuid
from pathlib import Path

import dagster as dg
import numpy as np
import pyarrow.parquet as pq
import pytest

from pipelines import service
from pipelines.config import load_pipeline_config
from pipelines.dagster import jobs
from pipelines.dagster import run_assets as ra
from pipelines.settings import Settings, open_catalog
from sensors.runformat import run_id_for
from sensors.simulator import ScanConfig, save_run, simulate_run
from storage.catalog import Catalog
from storage.store import Store

from .helpers import assert_same_datasets
from .pg import fresh_database, local_server

pytestmark = [pytest.mark.dagster, pytest.mark.postgres, pytest.mark.slow]

ROOT = Path(__file__).resolve().parents[1]
SMALL = ScanConfig(n_frames=60, points_per_frame=600)
N_RUNS = 5


@pytest.fixture(scope="module")
def pg_url():
    with local_server() as (url, why):
        yield url


@pytest.mark.soak  # five Dagster run processes at once, each step its own process: `make test-soak`
def test_five_runs_in_parallel_with_the_multiprocess_executor(tmp_path, monkeypatch, launcher, pg_url):
    inbox, store_dir = tmp_path / "inbox", tmp_path / "store"
    shots = [100 * (i + 1) for i in range(N_RUNS)]
    paths = [save_run(simulate_run(launcher, s, np.random.default_rng(s), SMALL), inbox / run_id_for("L01", s, 0))
             for s in shots]
    catalog_url = (fresh_database(pg_url, f"bore_par_{uuid.uuid4().hex[:8]}") if pg_url
                   else f"sqlite:///{tmp_path / 'catalog.sqlite'}")
    # the step processes rebuild the definitions from the environment, like a deployment's code location
    monkeypatch.setenv("BORE_STORE", str(store_dir))
    monkeypatch.setenv("BORE_INBOX", str(inbox))
    monkeypatch.setenv("BORE_CATALOG_URL", catalog_url)
    monkeypatch.delenv("BORE_CONFIG", raising=False)
    Store(store_dir)
    cat = Catalog(catalog_url)
    # one Dagster instance shared by the five run processes (PostgreSQL storage like the deployment's
    # deploy/dagster.yaml when a server is available, else Dagster's default SQLite storage)
    home = tmp_path / "dagster_home"
    home.mkdir()
    if pg_url:
        dg_url = fresh_database(pg_url, f"dagster_par_{uuid.uuid4().hex[:8]}").replace("+psycopg", "+psycopg2")
        (home / "dagster.yaml").write_text(f"storage:\n  postgres:\n    postgres_url: {dg_url}\n"
                                           "telemetry:\n  enabled: false\n")
    else:
        (home / "dagster.yaml").write_text("telemetry:\n  enabled: false\n")
    # the code under test (this checkout) first on the path of the run and step processes, whatever
    # checkout the virtualenv's editable install points at
    env = {**os.environ, "DAGSTER_HOME": str(home),
           "PYTHONPATH": os.pathsep.join([str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p])}
    instance = dg.DagsterInstance.from_config(str(home))
    instance.add_dynamic_partitions(ra.RUNS.name, [p.name for p in paths])
    # each run in its own process, as a deployment's run launcher starts them; all five at once
    exe = str(Path(sys.executable).parent / "dagster")
    procs = [subprocess.Popen([exe, "job", "execute", "-m", "pipelines.dagster.definitions", "-j", jobs.parallel_ingest_job.name,
                               "--tags", json.dumps({"dagster/partition": p.name})], env=env, cwd=tmp_path,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True) for p in paths]
    errors = [pr.communicate(timeout=900)[1] for pr in procs]
    assert all(pr.returncode == 0 for pr in procs), [e[-3000:] for e, pr in zip(errors, procs) if pr.returncode]
    records = instance.get_run_records(dg.RunsFilter(job_name=jobs.parallel_ingest_job.name))
    assert len(records) == N_RUNS and all(r.dagster_run.status == dg.DagsterRunStatus.SUCCESS for r in records)
    if N_RUNS > 1:  # they really overlapped in time
        assert max(r.start_time for r in records) < min(r.end_time for r in records)
    for r in records:  # each step in its own process (the multiprocess executor)
        pids = [e.dagster_event.pid for e in instance.all_logs(r.dagster_run.run_id)
                if e.dagster_event and e.dagster_event.event_type_value == "STEP_START"]
        assert len(pids) == len(ra.PER_RUN) and len(set(pids)) == len(pids)
    instance.dispose()
    store = Store(store_dir)
    got = store.query("SELECT run_id, shot_count FROM runs ORDER BY shot_count").to_pylist()
    assert [r["shot_count"] for r in got] == shots
    assert sorted(r["run_id"] for r in got) == sorted(p.name for p in paths)
    assert not any((store_dir / ".staging").iterdir())
    assert len(list(store_dir.glob("runs/*/*/run_id=*"))) == N_RUNS
    # each run complete and equal to a sequential ingest of the same folder, every dataset bit for bit:
    # a plain `bore ingest` in a process of its own (a user's), and `service.ingest_run` in this pytest
    # process after whatever the suite ran before it (issue 19: in two CI runs the in-process region
    # summaries once read ~12 um off; docs/determinism.md)
    ref_env = {k: v for k, v in env.items() if not k.startswith("BORE_")}
    r = subprocess.run([sys.executable, "-m", "pipelines.cli", "ingest", *map(str, paths), "--store",
                        str(tmp_path / "reference"), "--no-refresh"], env=ref_env, capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    here = Store(tmp_path / "in-process")
    here_catalog = open_catalog(here, Settings(store=str(here.root)))  # SQLite in that store
    for p in paths:
        assert service.ingest_run(p, here, here_catalog, load_pipeline_config(None)).ok
    here_catalog.close()
    for ref in (Store(tmp_path / "reference"), here):
        assert_same_datasets(store, ref)
    for f in store_dir.glob("runs/*/*/*/v=*/*.parquet"):
        pq.read_table(f)  # every file whole
    rows = {r["run_id"]: r for r in cat.runs()}
    assert set(rows) == {p.name for p in paths}
    for p in paths:
        r = rows[p.name]
        assert r["status"] == "ingested" and r["reason"] is None
        assert r["store_path"] and (store_dir / r["store_path"]).exists()
    cat.close()
