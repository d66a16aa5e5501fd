"""Readers and writers (issue 11, items 2 and 5): a reader never takes the writer's lock nor waits for
it, and always sees one committed state: during repeated replace-writes of one run, every query sees
that run whole (its runs row and its poses of the same version), never missing; a snapshot sees one
state across queries and table reads."""
import subprocess
import sys
import textwrap
import threading
import time

import numpy as np
import pytest

from pipelines.bench.fleet import FleetSpec, _bins, synth_run_tables
from storage.store import Store

pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


RUN = "L01-000200-a"


def _tables(frames: int, seed: int):
    profile, bins = _bins()
    return synth_run_tables(FleetSpec(launchers=1, inspections=1, frames=frames), 0, 0, bins, profile,
                            np.random.default_rng(seed))


def _write(store, frames, seed=0):
    store.write_run(RUN, "L01", 200, _tables(frames, seed), {"config.json": b"{}\n"})


CONSISTENT = ("SELECT r.n_frames, (SELECT count(*) FROM poses p WHERE p.run_id = r.run_id) AS n_poses, "
              "(SELECT count(*) FROM straightness s WHERE s.run_id = r.run_id) AS n_straightness, "
              "(SELECT count(DISTINCT frame) FROM deviation d WHERE d.run_id = r.run_id) AS n_dev_frames "
              "FROM runs r WHERE r.run_id = ?")


def test_a_reader_during_replace_writes_always_sees_one_whole_version(tmp_path):
    """100 reads (25 of them snapshots) while one run is replaced again and again (the soak: 400)."""
    _reader_during_replace_writes(tmp_path, reads=100)


@pytest.mark.soak
def test_four_hundred_reads_during_replace_writes(tmp_path):
    _reader_during_replace_writes(tmp_path, reads=400)


def _reader_during_replace_writes(tmp_path, reads: int):
    root = tmp_path / "s"
    writer = Store(root)
    _write(writer, 5)
    sizes = [5 + (i * 7) % 23 for i in range(400)]
    stop = threading.Event()

    def write_loop():
        i = 0
        while not stop.is_set():
            _write(writer, sizes[i % len(sizes)], i)
            i += 1
    t = threading.Thread(target=write_loop, daemon=True)
    t.start()
    reader = Store(root)  # another store object: its own cached connection
    seen, bad, versions = 0, [], set()
    try:
        while seen < reads or len(versions) < 5:
            rows = reader.query(CONSISTENT, [RUN]).to_pylist()
            seen += 1
            if len(rows) != 1 or len({rows[0]["n_frames"], rows[0]["n_poses"], rows[0]["n_straightness"],
                                      rows[0]["n_dev_frames"]}) != 1:
                bad.append(rows)
            else:
                versions.add(rows[0]["n_frames"])
            if seen % 4:
                continue
            # a snapshot: two queries and a table read agree, whatever is committed meanwhile
            with reader.snapshot():
                a = reader.query("SELECT n_frames FROM runs WHERE run_id = ?", [RUN]).column(0).to_pylist()
                poses = reader.read_run_table(RUN, "poses", ["frame"]).num_rows
                time.sleep(0.002)
                b = reader.query("SELECT count(*) FROM poses WHERE run_id = ?", [RUN]).column(0).to_pylist()
                if not (a == b == [poses]):
                    bad.append(("snapshot", a, b, poses))
            assert seen < 25 * reads, "the writer made no progress"
    finally:
        stop.set()
        t.join(60)
    assert bad == [], bad[:5]
    assert seen >= reads and len(versions) >= 5  # the reader did see the run change


def test_reader_does_not_wait_for_a_writer_holding_the_lock(tmp_path):
    root = tmp_path / "s"
    _write(Store(root), 12)
    env_code = textwrap.dedent(f"""
        import sys, time
        from storage.store import Store
        with Store({str(root)!r}).lock():
            print("locked", flush=True)
            time.sleep(60)
    """)
    holder = subprocess.Popen([sys.executable, "-c", env_code], stdout=subprocess.PIPE, text=True)
    try:
        assert holder.stdout.readline().strip() == "locked"
        t0 = time.perf_counter()
        reader = Store(root)
        n = reader.query("SELECT n_frames FROM runs").column(0).to_pylist()
        assert n == [12] and time.perf_counter() - t0 < 1.0
        # the CLI too: `bore query` takes as long as it takes without a writer (Python start-up and
        # imports, ~1-2 s on a loaded machine), not the 60 s the writer holds the lock
        cmd = [sys.executable, "-m", "pipelines.cli", "query", "--store", str(root), "SELECT count(*) AS n FROM poses"]
        t0 = time.perf_counter()
        r = subprocess.run(cmd, capture_output=True, text=True, timeout=30)
        locked_s = time.perf_counter() - t0
        assert r.returncode == 0 and "12" in r.stdout, r.stderr
    finally:
        holder.kill()
        holder.wait()
    t0 = time.perf_counter()
    subprocess.run(cmd, capture_output=True, text=True, timeout=30, check=True)
    free_s = time.perf_counter() - t0
    assert locked_s < free_s + 1.0, (locked_s, free_s)


@pytest.mark.parametrize("where", ["files", "commit"])
def test_a_writer_killed_leaves_the_last_committed_state(tmp_path, where):
    """kill -9 of a writer during its files or right after the commit: the next reader sees the last
    committed state, the next writer cleans up."""
    root = tmp_path / "s"
    _write(Store(root), 9)
    code = textwrap.dedent(f"""
        import os, signal, numpy as np
        from storage.store import Store
        from tests.test_store_concurrency import _tables, RUN
        store = Store({str(root)!r})
        if {where!r} == "files":
            real = Store._stage
            def dying(self, txn, key, data):
                real(self, txn, key, data)
                if len(os.listdir(self.root / key.rpartition("/")[0])) == 2:
                    os.kill(os.getpid(), signal.SIGKILL)
            Store._stage = dying
        else:
            import storage.userdb as u
            def dying(store, man):
                os.kill(os.getpid(), signal.SIGKILL)
            u.refresh = dying
        store.write_run(RUN, "L01", 200, _tables(17, 1), {{}})
    """)
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert r.returncode == -9, r.stderr
    want = 9 if where == "files" else 17
    assert Store(root).query("SELECT n_frames FROM runs").column(0).to_pylist() == [want]
    assert Store(root).query("SELECT count(*) FROM poses").column(0).to_pylist() == [want]
    store = Store(root)
    store.vacuum()
    assert not any((root / ".staging").iterdir())
    assert len(list(root.glob("runs/*/*/*/v=*"))) == (1 if where == "files" else 2)  # the replaced one: grace
    import duckdb
    con = duckdb.connect(str(root / "bore.duckdb"), read_only=True)
    assert con.execute("SELECT n_frames FROM runs").fetchall() == [(want,)]
    con.close()
