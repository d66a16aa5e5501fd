"""`bore ingest` processes racing and dying (issue 11, item 5), in real subprocesses:

- 3 pairs and 2 triples of concurrent ingests of the same new run (the soak: 6 and 4): no
  "unexpected" error, every one exits 0, one stored run, the catalog consistent (ingested, one
  attempt per process), nothing stale;
- ``kill -9`` during ingests into a store with other runs: no stored data lost, no run left
  ``processing`` after the next command, no stale trends shown as current (the refresh state tells).
  ``make test`` kills one ingest in each phase, at the moment the store shows it has begun (processing,
  writing the run's files, the run committed, writing the fleet files, the fleet committed); the soak
  (``make test-soak``) kills 20 at random moments.
"""
from __future__ import annotations

import json
import os
import shutil
import signal
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from pipelines import service
from pipelines.fleet import compute_launcher, load_limits
from pipelines.freshness import fleet_status
from sensors.simulator import LauncherModel, ScanConfig, save_run, simulate_run
from storage.catalog import Catalog
from storage.store import Store

pytestmark = pytest.mark.slow

ROOT = Path(__file__).resolve().parents[1]
SMALL = ScanConfig(n_frames=60, points_per_frame=600)
DATASETS = ("runs", "poses", "deviation", "straightness", "region_summary")


def bore(*args) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("BORE_CATALOG_URL", None)
    return subprocess.Popen([sys.executable, "-m", "pipelines.cli", *map(str, args)], cwd=ROOT, env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def counts(store: Store) -> dict:
    out = {}
    for name in DATASETS:
        for r in store.query(f"SELECT run_id, count(*) AS n FROM {name} GROUP BY run_id").to_pylist():
            out[(name, r["run_id"])] = r["n"]
    return out


def _copy(run: Path, dest: Path, **meta) -> Path:
    shutil.copytree(run, dest)
    doc = json.loads((dest / "run.json").read_text())
    doc.update(meta)
    (dest / "run.json").write_text(json.dumps(doc))
    return dest


def _stale_shown_as_current(store: Store, limits) -> list[str]:
    """Launchers whose state says current but whose stored trends are not what their runs give."""
    bad = []
    for s in fleet_status(store):
        if s["stale"]:
            continue
        tables, _ = compute_launcher(store, s["launcher_id"], limits)

        def key(r):
            rate = r["rate_um_per_shot"]
            return r["region"], r["metric"], r["n_runs"], r["epoch"], None if rate is None or rate != rate else rate
        want = sorted(map(key, tables["wear_trends"].to_pylist()))
        got = sorted(map(key, store.query("SELECT * FROM wear_trends WHERE launcher_id = ?",
                                          [s["launcher_id"]]).to_pylist()))
        if want != got:
            bad.append(s["launcher_id"])
    return bad


def test_concurrent_ingests_of_the_same_new_run(tmp_path, launcher, profile):
    """3 pairs and 2 triples of `bore ingest` of the same new run at once (the soak: 6 and 4)."""
    _concurrent_ingests_of_the_same_new_run(tmp_path, launcher, profile, [2] * 3 + [3] * 2)


@pytest.mark.soak
def test_ten_rounds_of_concurrent_ingests_of_the_same_new_run(tmp_path, launcher, profile):
    _concurrent_ingests_of_the_same_new_run(tmp_path, launcher, profile, [2] * 6 + [3] * 4)


def _concurrent_ingests_of_the_same_new_run(tmp_path, launcher, profile, rounds: list[int]):
    store_dir = tmp_path / "store"
    base = save_run(simulate_run(launcher, 300, np.random.default_rng(1), SMALL), tmp_path / "base")
    other = save_run(simulate_run(LauncherModel.build("L02", profile, seed=12, bore_length_mm=2000.0), 0,
                                  np.random.default_rng(2), SMALL), tmp_path / "other")
    store = Store(store_dir)
    assert service.ingest_runs([other], store, Catalog(store_root=store_dir)).exit_code == 0
    unexpected, bad_exit = [], []
    for k, n in enumerate(rounds):
        run = _copy(base, tmp_path / "runs" / f"race-{k}", run_id=f"L01-race-{k:02d}", shot_count=300 + k)
        procs = [bore("ingest", run, "--store", store_dir) for _ in range(n)]
        for p in procs:
            out, err = p.communicate(timeout=600)
            if "unexpected" in out + err or "Traceback" in out + err:
                unexpected.append((k, err.strip()))
            if p.returncode != 0:
                bad_exit.append((k, p.returncode, err.strip()))
    assert unexpected == [] and bad_exit == []
    store = Store(store_dir)
    got = counts(store)
    for k in range(len(rounds)):
        rid = f"L01-race-{k:02d}"
        assert store.query("SELECT count(*) AS n FROM runs WHERE run_id = ?", [rid]).to_pylist() == [{"n": 1}]
        assert got[("poses", rid)] == 60 and got[("runs", rid)] == 1
    cat = Catalog(store_root=store_dir)
    rows = {r["run_id"]: r for r in cat.runs(launcher_id="L01")}
    assert [(r["status"], r["last_attempt_status"], r["attempts"]) for r in rows.values()] == \
        [("ingested", "ingested", n) for n in rounds]
    assert [r["launcher_id"] for r in cat.launchers()] == ["L01", "L02"]
    assert not [p for p in (store_dir / ".staging").iterdir()]  # no leftovers of interrupted writes
    assert not any(s["stale"] for s in fleet_status(store))
    assert _stale_shown_as_current(store, load_limits(store_dir)) == []


def _processing(store_dir: Path) -> set[str]:
    """The runs whose latest attempt the catalog shows ``processing`` (read-only, no lock taken)."""
    try:
        con = sqlite3.connect(f"file:{store_dir / 'catalog.sqlite'}?mode=ro", uri=True, timeout=0.05)
        try:
            return {r[0] for r in con.execute("SELECT run_id FROM inspection_runs WHERE last_attempt_status = 'processing'")}
        finally:
            con.close()
    except sqlite3.Error:  # locked by the writer at this instant: looked at again in a millisecond
        return set()


def _state(store_dir: Path) -> dict:
    """What the store folder shows of a writer's progress: the runs being processed (an attempt
    begun), intents of writes in progress, the manifest's inode (replaced by each commit)."""
    def sig(p):
        try:
            st = p.stat()
            return st.st_ino, st.st_mtime_ns, st.st_size
        except FileNotFoundError:
            return None
    return {"processing": _processing(store_dir),
            "intents": {p.name for p in (store_dir / ".staging").glob("*.intent")},
            "manifest": sig(store_dir / "manifest.json")}


#: the phases of an ingest, and when the store shows one has begun (``seen``: the states so far)
PHASES = {
    "processing": lambda first, now, seen: bool(now["processing"]),
    "writing the run": lambda first, now, seen: bool(now["intents"]),
    "run committed": lambda first, now, seen: now["manifest"] != first["manifest"],
    # an intent of another write than the run's (whose intents go only after its commit)
    "writing the fleet": lambda first, now, seen: bool(seen["committed"] and now["intents"] - seen["run_intents"]),
    "fleet committed": lambda first, now, seen: (seen["committed"] and now["manifest"] != seen["committed"]),
}


def _kill_at(p: subprocess.Popen, store_dir: Path, phase: str, first: dict, timeout_s: float = 300) -> bool:
    """``kill -9`` of ``p`` as soon as the store shows ``phase`` has begun; False if it exited before."""
    seen = {"committed": None, "run_intents": set()}
    deadline = time.monotonic() + timeout_s
    while p.poll() is None:
        now = _state(store_dir)
        if seen["committed"] is None:
            seen["run_intents"] |= now["intents"]
            if now["manifest"] != first["manifest"]:
                seen["committed"] = now["manifest"]
        if PHASES[phase](first, now, seen):
            os.kill(p.pid, signal.SIGKILL)
            p.communicate()
            return True
        assert time.monotonic() < deadline, f"no {phase!r} seen"
        time.sleep(0.001)
    p.communicate()
    return False


def _store_with_runs(tmp_path, launcher, profile, scan: ScanConfig):
    """A store holding four runs of two launchers; the sources of those and of two more."""
    store_dir = tmp_path / "store"
    sources = {}
    for lid, model in (("L01", launcher), ("L02", LauncherModel.build("L02", profile, seed=12, bore_length_mm=2000.0))):
        for shots in (0, 300, 600):
            sim = simulate_run(model, shots, np.random.default_rng(shots + len(sources)), scan)
            sources[f"{lid}-{shots:06d}-a"] = save_run(sim, tmp_path / "src" / f"{lid}-{shots:06d}-a")
    first = [p for rid, p in sources.items() if not rid.endswith("600-a")]
    store = Store(store_dir)
    assert service.ingest_runs(first, store, Catalog(store_root=store_dir)).exit_code == 0
    return store_dir, sources


class _Audit:
    """After each kill: the next command opens the catalog, and the store is checked."""

    def __init__(self, store_dir: Path):
        self.store_dir, self.limits = store_dir, load_limits(store_dir)
        self.kept = counts(Store(store_dir))  # the data that must never be lost
        self.processing_left = self.stale_flagged = 0
        self.after_kill: dict[str, int] = {}  # the killed run's latest attempt, as the next command sees it
        self.lost, self.shown_as_current = [], []

    def __call__(self, p: subprocess.Popen, src: Path):
        r = bore("runs", "--store", self.store_dir, "--format", "json")
        out, err = r.communicate(timeout=300)
        assert r.returncode == 0, err
        runs = json.loads(out)
        self.processing_left += sum(x["status"] == "processing" or x["last_attempt_status"] == "processing"
                                    for x in runs)
        if p.returncode == -signal.SIGKILL:
            rid = json.loads((src / "run.json").read_text())["run_id"]
            state = next((f"{x['status']}/{x['last_attempt_status']}" for x in runs if x["run_id"] == rid),
                         "not yet seen")
            self.after_kill[state] = self.after_kill.get(state, 0) + 1
        st = Store(self.store_dir)
        now = counts(st)
        self.lost += [k for k, n in self.kept.items() if now.get(k) != n]
        self.stale_flagged += sum(bool(s["stale"]) for s in fleet_status(st))
        self.shown_as_current += _stale_shown_as_current(st, self.limits)
        for k, n in now.items():  # a new run that was stored whole is data too, from now on
            self.kept.setdefault(k, n)

    def summary(self) -> str:
        return (f"lost {len(self.lost)}, left processing {self.processing_left}, killed runs after the next "
                f"command (status/last attempt) {self.after_kill}, stale launchers flagged {self.stale_flagged}, "
                f"stale shown as current {len(self.shown_as_current)}")

    def assert_clean(self):
        assert self.lost == [] and self.processing_left == 0 and self.shown_as_current == []
        r = bore("refresh", "--store", self.store_dir)
        out, err = r.communicate(timeout=600)
        assert r.returncode == 0, err
        st = Store(self.store_dir)
        assert not any(s["stale"] for s in fleet_status(st))
        assert _stale_shown_as_current(st, self.limits) == []


def test_a_kill_9_in_each_phase_of_an_ingest(tmp_path, launcher, profile):
    """One ``kill -9`` in each phase of an ingest, new runs and re-ingests of stored ones by turns."""
    # small runs: the phases do not depend on the run's size
    store_dir, sources = _store_with_runs(tmp_path, launcher, profile, SMALL)
    audit = _Audit(store_dir)
    killed = []
    for k, phase in enumerate(PHASES):
        if k % 2 == 0:  # a new run
            src = _copy(sources["L02-000600-a"], tmp_path / "new" / f"n{k}", run_id=f"L02-new-{k:02d}",
                        shot_count=900 + 100 * k)
        else:  # a re-ingest of a stored one
            src = sources["L01-000300-a" if k == 1 else "L02-000300-a"]
        first = _state(store_dir)
        p = bore("ingest", src, "--store", store_dir)
        if _kill_at(p, store_dir, phase, first):
            killed.append(phase)
        audit(p, src)
    print(f"\nkill -9 by phase: killed in {killed} of {list(PHASES)}; {audit.summary()}")
    assert killed == list(PHASES), f"ingests ended before their phase was seen: {set(PHASES) - set(killed)}"
    audit.assert_clean()


@pytest.mark.soak
def test_twenty_kill_9_during_ingests(tmp_path, launcher, profile):
    rng = np.random.default_rng(2026)
    store_dir, sources = _store_with_runs(tmp_path, launcher, profile, ScanConfig(n_frames=200, points_per_frame=1000))
    # how long an uninterrupted ingest takes here (the kills are spread over it)
    t0 = time.perf_counter()
    p = bore("ingest", sources["L01-000600-a"], "--store", store_dir)
    assert p.wait(600) == 0, p.stderr.read()
    duration = time.perf_counter() - t0
    elapsed = [duration]
    audit = _Audit(store_dir)
    candidates = list(sources.values())
    kills = finished = new_runs = 0
    while kills < 20:
        if rng.random() < 0.4:  # a new run, else a re-ingest of a stored one
            new_runs += 1
            src = _copy(sources["L02-000600-a"], tmp_path / "new" / f"n{new_runs}",
                        run_id=f"L02-new-{new_runs:02d}", shot_count=900 + 100 * new_runs)
        else:
            src = candidates[rng.integers(len(candidates))]
        p = bore("ingest", src, "--store", store_dir)
        t_start = time.perf_counter()
        # half of the kills anywhere, half in the last part (store write, catalog, fleet refresh)
        d = float(np.median(elapsed[-5:]))
        time.sleep(rng.uniform(0.3, d) if rng.random() < 0.5 else rng.uniform(0.6 * d, 1.02 * d))
        if p.poll() is not None:
            finished += 1
            elapsed.append(time.perf_counter() - t_start)  # how long an ingest takes now (the machine is shared)
            p.communicate()
        else:
            os.kill(p.pid, signal.SIGKILL)
            p.communicate()
            kills += 1
        audit(p, src)
    print(f"\nkill -9: {kills} kills ({finished} ingests finished before their kill), uninterrupted ingest "
          f"{duration:.1f} s; {audit.summary()}")
    audit.assert_clean()
