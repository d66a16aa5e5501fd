"""Live check of the service under ``dagster dev``: start it on 127.0.0.1 with a fresh DAGSTER_HOME,
store and inbox, drop N simulated runs into the inbox (written in place, DONE last), wait until the
catalog shows every run ingested, then verify through the GraphQL API and the instance that each run
was ingested by exactly one Dagster run, every check passed, and the fleet assets were refreshed after
the last run was stored. Stops the server it started.

    .venv/bin/python tools/live_dagster_check.py --runs 5 --frames 300
"""
from __future__ import annotations

import argparse
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
import urllib.request
from collections import Counter
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# this checkout's code, here and in dagster dev (PYTHONPATH below), not the editable install's
sys.path.insert(0, str(ROOT))


def gql(port: int, query: str) -> dict:
    req = urllib.request.Request(f"http://127.0.0.1:{port}/graphql", data=json.dumps({"query": query}).encode(),
                                 headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(req, timeout=30) as r:
        return json.loads(r.read())


def main() -> int:
    ap = argparse.ArgumentParser()
    ap.add_argument("--runs", type=int, default=5)
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--work", default="/tmp/bore-live")
    ap.add_argument("--timeout", type=float, default=600)
    args = ap.parse_args()
    work = Path(args.work)
    shutil.rmtree(work, ignore_errors=True)
    home, store, inbox = work / "dagster_home", work / "store", work / "inbox"
    for p in (home, inbox):
        p.mkdir(parents=True)
    (home / "dagster.yaml").write_text("telemetry:\n  enabled: false\n"
                                       "concurrency:\n  runs:\n    max_concurrent_runs: 2\n")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    env = dict(os.environ, DAGSTER_HOME=str(home), BORE_STORE=str(store), BORE_INBOX=str(inbox),
               PYTHONPATH=os.pathsep.join([str(ROOT)] + [p for p in [os.environ.get("PYTHONPATH")] if p]))
    env.pop("BORE_CATALOG_URL", None)
    bin_dir = Path(sys.executable).parent
    log = open(work / "dagster-dev.log", "w")
    proc = subprocess.Popen([str(bin_dir / "dagster"), "dev", "-m", "pipelines.dagster.definitions", "-h", "127.0.0.1",
                             "-p", str(port)], cwd=ROOT, env=env, stdout=log,
                            stderr=subprocess.STDOUT, start_new_session=True)
    t_start = time.time()
    try:
        while True:
            try:
                if "data" in gql(port, "{ version }"):
                    break
            except OSError:
                pass
            if proc.poll() is not None or time.time() - t_start > 180:
                print("dagster dev did not come up; see", work / "dagster-dev.log")
                return 1
            time.sleep(1)
        print(f"dagster dev up on 127.0.0.1:{port} after {time.time() - t_start:.0f} s")
        import numpy as np

        from sensors.runformat import default_profile_path, load_profile
        from sensors.runformat import run_id_for
        from sensors.simulator import LauncherModel, ScanConfig, save_run, simulate_run

        model = LauncherModel.build("L07", load_profile(default_profile_path()), seed=7)
        scan = ScanConfig(n_frames=args.frames)
        shots = [150 * i for i in range(args.runs)]
        t_drop = time.time()
        for sh in shots:  # written straight into the inbox: DONE is the last file, so no half run is taken
            save_run(simulate_run(model, sh, np.random.default_rng(sh), scan), inbox / run_id_for("L07", sh))
        ids = [run_id_for("L07", sh) for sh in shots]
        print(f"dropped {len(ids)} runs ({args.frames} frames each) in {time.time() - t_drop:.0f} s")
        from pipelines.settings import Settings, open_catalog, open_store

        settings = Settings(store=str(store), inbox=str(inbox))
        cat = open_catalog(str(store), settings)  # a str: open_catalog takes a Path's .root ("/") for a store's
        while True:
            rows = {r["run_id"]: r["status"] for r in cat.runs()}
            done = [i for i in ids if rows.get(i) in ("ingested", "failed")]
            if len(done) == len(ids):
                break
            if time.time() - t_drop > args.timeout:
                print("timeout; catalog:", rows)
                return 1
            time.sleep(2)
        print(f"all {len(ids)} runs ended in the catalog {time.time() - t_drop:.0f} s after the first was dropped")
        # let the fleet sensor see the last stored event, and the runs settle
        deadline = time.time() + 120
        while time.time() < deadline:
            res = gql(port, "{ runsOrError { ... on Runs { results { runId jobName status "
                            "tags { key value } } } } }")["data"]["runsOrError"]["results"]
            busy = [r for r in res if r["status"] in ("QUEUED", "STARTING", "STARTED", "NOT_STARTED")]
            fleet_after = False
            if not busy:
                import dagster as dg

                with dg.DagsterInstance.from_config(str(home)) as inst:
                    def last(key):
                        recs = inst.fetch_materializations(dg.AssetKey(key), limit=1).records
                        return recs[0].storage_id if recs else 0
                    fleet_after = last("wear_trends") > last("stored_run") > 0
                if fleet_after:
                    break
            time.sleep(3)
        status = {i: r for i, r in {r["run_id"]: r for r in cat.runs()}.items()}
        ingest_runs = [r for r in res if r["jobName"] == "ingest_run_job"]
        parts = Counter(next(t["value"] for t in r["tags"] if t["key"] == "dagster/partition") for r in ingest_runs)
        keys = Counter(next((t["value"] for t in r["tags"] if t["key"] == "dagster/run_key"), None)
                       for r in ingest_runs)
        fleet_runs = [r for r in res if r["jobName"] == "fleet_job"]
        # the fleet asset sensor names the launchers whose runs were stored (here only L07)
        fleet_launchers = {next((t["value"] for t in r["tags"] if t["key"] == "bore/launchers"), None)
                           for r in fleet_runs}
        import dagster as dg

        with dg.DagsterInstance.from_config(str(home)) as inst:
            evals = []
            for r in ingest_runs:
                for ev in inst.all_logs(r["runId"], of_type=dg.DagsterEventType.ASSET_CHECK_EVALUATION):
                    evals.append(ev.dagster_event.event_specific_data)
        passed = Counter(e.check_name for e in evals if e.passed)
        failed = [e.check_name for e in evals if not e.passed]
        st = open_store(store, settings)
        n_store = st.query("SELECT count(*) AS n, count(DISTINCT run_id) AS d FROM runs").to_pylist()[0]
        trends = st.query("SELECT max(n_runs) AS n FROM wear_trends").to_pylist()[0]["n"]
        print("catalog:", {i: status[i]["status"] for i in ids})
        print("ingest_run_job runs per partition:", dict(parts), "statuses:",
              dict(Counter(r["status"] for r in ingest_runs)))
        print("run keys:", dict(keys))
        print("fleet_job runs:", len(fleet_runs), dict(Counter(r["status"] for r in fleet_runs)),
              "| wear_trends materialised after the last stored run:", fleet_after, "| launchers:", fleet_launchers)
        print("checks passed:", dict(passed), "failed:", failed)
        print(f"store: {n_store['n']} runs rows, {n_store['d']} distinct; wear_trends n_runs {trends}")
        ok = (all(status[i]["status"] == "ingested" for i in ids) and all(parts[i] == 1 for i in ids)
              and len(parts) == len(ids) and all(v == 1 for v in keys.values()) and not failed
              and sum(passed.values()) == 6 * len(ids) and n_store["n"] == n_store["d"] == len(ids)
              and trends == len(ids) and fleet_after and fleet_launchers == {"L07"})
        print("RESULT:", "OK" if ok else "NOT OK")
        return 0 if ok else 1
    finally:
        os.killpg(proc.pid, signal.SIGTERM)
        try:
            proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            os.killpg(proc.pid, signal.SIGKILL)
        log.close()


if __name__ == "__main__":
    sys.exit(main())
