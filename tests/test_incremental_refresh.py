"""The incremental fleet refresh (issue 22, item 2): after each of N runs, the refresh from what the
last one carried gives the same bits as a refresh from scratch, in every fleet dataset, through
appends, a maintenance, an event, a run inserted earlier in the order, a run replaced, a run removed
and a new comparable epoch; and an appended run costs reading that run and its predecessor only.
Runs are synthesised at the grid level (pipelines/bench/fleet_synth.py), so the refreshes read real
stored files of the real layout."""
from __future__ import annotations

import copy
import threading

import numpy as np
import pyarrow as pa
import pytest

from pipelines.bench.fleet_synth import FleetSpec, _bins, synth_run
from pipelines.fleet import compute_launcher, load_limits, refresh_launcher
from pipelines.fleet_carry import Carry, config_hash, cover, summarise_run
from pipelines.fleet import FleetConfig
from pipelines import freshness
from storage.fleet import FLEET_SCHEMAS, RUNS_FINGERPRINT_SQL
from storage.store import Store
from tests.helpers import scale_profile

pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


SPEC = FleetSpec(launchers=1, inspections=9, frames=90, shots_per_inspection=1000, maintained_at=6, events_from=3,
                 pit_um_per_shot=(0.1, 0.3))


def bit_equal(a: pa.Table, b: pa.Table) -> list[str]:
    """The columns in which two tables differ, floats compared by their bits (NaN, -0.0 included)."""
    if a.schema != b.schema or a.num_rows != b.num_rows:
        return [f"schema or rows: {a.num_rows} vs {b.num_rows}"]
    bad = []
    for name in a.column_names:
        x, y = a[name].combine_chunks(), b[name].combine_chunks()
        if not x.is_null().equals(y.is_null()):
            bad.append(name)
        elif pa.types.is_floating(x.type):
            xs, ys = (np.asarray(v.fill_null(0).to_numpy(zero_copy_only=False)) for v in (x, y))
            if xs.tobytes() != ys.tobytes():
                bad.append(name)
        elif x.to_pylist() != y.to_pylist():
            bad.append(name)
    return bad


def assert_refresh_equals_full(store, launcher_id="L01"):
    """Refresh incrementally (from the stored carry), then compare every fleet dataset with a refresh
    from scratch of the same state. Returns the incremental refresh's counts."""
    limits = load_limits(store.root)
    counts = refresh_launcher(store, launcher_id, limits)
    full, _ = compute_launcher(store, launcher_id, limits, previous=None)
    for name in FLEET_SCHEMAS:
        if name == "fleet_state":
            continue
        stored = store.read_fleet(launcher_id, name)
        assert not bit_equal(stored, full[name]), (name, bit_equal(stored, full[name]))
    return counts


@pytest.fixture()
def synth():
    bp = _bins()

    def make(k, run_id=None, seed=None, spec=SPEC, bins_profile=None):
        run = list(synth_run(spec, 0, k, np.random.default_rng([7, k] if seed is None else seed), bins_profile or bp))
        if run_id is not None:  # the same inspection under another run id
            run[0] = run_id
            run[3] = {n: t.set_column(t.schema.get_field_index("run_id"), "run_id", pa.array([run_id] * t.num_rows))
                      for n, t in run[3].items()}
        return tuple(run)
    return make


def test_incremental_refresh_after_each_run_equals_a_full_refresh(tmp_path, synth, profile):
    store = Store(tmp_path / "s")
    order = [0, 1, 3, 4, 5, 6, 7, 8]  # inspection 2 comes late (below)
    reads = []
    for n, k in enumerate(order, 1):
        store.write_run(*synth(k))
        c = assert_refresh_equals_full(store)
        reads.append(c["runs_read"])
        assert c["n_runs"] == n and c["runs_carried"] == n - 1
    # an appended run reads itself and its predecessor (the first run: itself), nothing else
    assert reads == [1] + [2] * (len(order) - 1)
    full, counts = compute_launcher(store, "L01", load_limits(store.root))
    assert counts["findings"] > 0 and counts["events"] == 1 and counts["alerts"] > 0  # a rich history
    assert {r["since_maintenance_shot_count"] for r in full["epochs"].to_pylist()} == {7000}
    # an inspection stored late, before others in the order: the epoch is folded again, same result
    store.write_run(*synth(2))
    c = assert_refresh_equals_full(store)
    assert c["runs_carried"] == 0 and c["runs_read"] == 9
    # a run replaced (re-ingested: a new version), then one removed
    store.write_run(*synth(5, seed=99))
    assert assert_refresh_equals_full(store)["runs_carried"] == 0
    assert store.delete_run("L01-009000-a")
    assert assert_refresh_equals_full(store)["n_runs"] == 8
    # another comparable epoch (a design profile of another shape), then back to the first
    p2 = copy.deepcopy(profile.to_dict())  # the session's profile must stay as it is
    scale_profile(1.01)(p2)
    from analytics.bins import ContourBins
    from analytics.profile import BoreProfile
    prof2 = BoreProfile.from_dict(p2)
    store.write_run(*synth(9, spec=FleetSpec(**{**SPEC.__dict__, "inspections": 11}),
                           bins_profile=(prof2, ContourBins.for_profile(prof2, 1.0))))
    c = assert_refresh_equals_full(store)
    assert c["epochs"] == 2 and c["runs_read"] == 1  # the new epoch's first run; the other epoch carried
    store.write_run(*synth(10, spec=FleetSpec(**{**SPEC.__dict__, "inspections": 11})))
    c = assert_refresh_equals_full(store)
    assert c["epochs"] == 2 and c["current_epoch"].startswith("concave")


def test_the_fingerprint_is_the_views(tmp_path, synth):
    """What a refresh says it covered (computed from the runs' files) is the text the fleet_status
    view computes from the runs view: else every launcher would show as stale."""
    store = Store(tmp_path / "s")
    for rid in ("L01-b", "L01-a", "L01-Ω", "L01-Z", "L01-ä"):
        store.write_run(*synth(1, run_id=rid))
    want = store.query(RUNS_FINGERPRINT_SQL).to_pylist()[0]
    got = cover([summarise_run(store, rid, str(e.location)) for rid, e in store.state().runs.items()])
    assert {k: want[k] for k in got} == got


def test_a_carry_of_another_configuration_is_not_used(tmp_path, synth):
    store = Store(tmp_path / "s")
    for k in (0, 1):
        store.write_run(*synth(k))
        refresh_launcher(store, "L01")
    carry = store.read_fleet("L01", "_refresh")
    assert Carry.loads(carry, config_hash(FleetConfig())) is not None
    assert Carry.loads(carry, config_hash(FleetConfig(reset_drop_um=10.0))) is None
    assert Carry.loads(b"not a carry", config_hash(FleetConfig())) is None
    store.write_run(*synth(2))
    _, c = compute_launcher(store, "L01", load_limits(store.root), FleetConfig(reset_drop_um=10.0), previous=carry)
    assert c["runs_carried"] == 0 and c["runs_read"] == 3


def test_two_refreshes_of_one_launcher_take_turns(tmp_path, synth):
    """Two threads refreshing the same launcher at once: the lease makes the second wait; it then
    finds the work done (or does the rest); the result is the full refresh's."""
    store_dir = tmp_path / "s"
    for k in range(4):
        Store(store_dir).write_run(*synth(k))
    limits = load_limits(store_dir)
    results, errors = [], []
    barrier = threading.Barrier(2)

    def refresh():
        try:
            barrier.wait()
            results.append(freshness.refresh_one(Store(store_dir), "L01", limits))
        except Exception as exc:  # noqa: BLE001 - collected and asserted below
            errors.append(exc)
    threads = [threading.Thread(target=refresh) for _ in range(2)]
    [t.start() for t in threads]
    [t.join(120) for t in threads]
    assert errors == [] and len(results) == 2 and results[0] == results[1]
    store = Store(store_dir)
    full, _ = compute_launcher(store, "L01", limits)
    for name in ("wear_trends", "findings", "alerts", "wear_rate_map", "events"):
        assert not bit_equal(store.read_fleet("L01", name), full[name]), name
    [s] = freshness.fleet_status(store)
    assert s["state"] == "current" and not s["stale"]
