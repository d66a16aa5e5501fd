"""Stores of the layout before fleet results were partitioned by launcher (``bore-store-manifest/1``:
one fleet file per dataset holding every launcher) open as they are: readers see every fleet row, the
first writer splits the files by launcher in its commit, and nothing changes for the views. A
manifest of a format this bore does not know is refused in one line."""
from __future__ import annotations

import json

import numpy as np
import pyarrow.parquet as pq
import pytest

from analytics.errors import StoreError
from pipelines.bench.fleet_synth import FleetSpec, _bins, synth_run
from pipelines.fleet import refresh_launcher
from storage.base import parquet_bytes
from storage.fleet import FLEET_SCHEMAS
from storage.manifest import LEGACY_FLEET
from storage.store import Store
from tests.test_incremental_refresh import bit_equal

pytestmark = pytest.mark.e2e  # a store or the `bore` command end to end: `make test`, not `make test-fast`


SPEC = FleetSpec(launchers=2, inspections=3, frames=30)


def _views(store):
    out = {}
    for name in FLEET_SCHEMAS:
        t = store.query(f"SELECT * FROM {name}")
        out[name] = t.sort_by([(c, "ascending") for c in t.column_names])
    return out


def _as_v1(root):
    """Rewrite a store's fleet results as the old layout had them: one file per dataset, every
    launcher's rows in it, named by a ``bore-store-manifest/1``."""
    store = Store(root)
    man = json.loads((root / "manifest.json").read_text())
    fleet = {}
    for name in FLEET_SCHEMAS:
        rel = f"fleet/{name}/00000000000000000001-0000000000aa.parquet"
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_bytes(parquet_bytes(store.read_fleet_all(name)))
        fleet[name] = rel
    for lid in man["fleet"]:
        for path in man["fleet"][lid]["files"].values():
            (root / path).unlink()
    man.update(format="bore-store-manifest/1", fleet=fleet, retired=[])
    (root / "manifest.json").write_text(json.dumps(man))


def test_a_v1_store_reads_as_it_is_and_its_first_writer_splits_the_fleet(tmp_path):
    root = tmp_path / "s"
    store = Store(root)
    bp = _bins()
    store.write_runs(synth_run(SPEC, li, k, np.random.default_rng([li, k]), bp) for li in range(2) for k in range(3))
    for lid in ("L01", "L02"):
        refresh_launcher(store, lid)
    before = _views(store)
    _as_v1(root)
    reader = Store(root)
    assert list(reader.state().fleet) == [LEGACY_FLEET]
    got = _views(reader)
    assert all(not bit_equal(got[n], before[n]) for n in FLEET_SCHEMAS)
    assert reader.read_fleet_all("wear_trends").num_rows == before["wear_trends"].num_rows > 0
    # the first writer (here: a run of another launcher) splits the old files in its commit
    writer = Store(root, grace_s=0)
    writer.write_run(*synth_run(FleetSpec(launchers=3, inspections=1, frames=30), 2, 0, np.random.default_rng(5), bp))
    man = json.loads((root / "manifest.json").read_text())
    assert man["format"] == "bore-store-manifest/2" and sorted(man["fleet"]) == ["L01", "L02"]
    assert all(p.startswith(f"fleet/launcher_id={lid}/v=") for lid, e in man["fleet"].items() for p in e["files"].values())
    assert all(not bit_equal(v, before[n]) for n, v in _views(Store(root)).items())
    # a refresh from the split files; the old files go once their grace period is over
    refresh_launcher(Store(root), "L01")
    writer.vacuum()
    assert not list(root.glob("fleet/wear_trends/*.parquet"))
    assert pq.read_table(next(root.glob("fleet/launcher_id=L02/v=*/wear_trends.parquet"))).num_rows > 0


def test_a_manifest_of_another_format_is_refused_in_one_line(tmp_path):
    root = tmp_path / "s"
    Store(root).write_run(*synth_run(SPEC, 0, 0, np.random.default_rng(0), _bins()))
    man = json.loads((root / "manifest.json").read_text())
    (root / "manifest.json").write_text(json.dumps(dict(man, format="bore-store-manifest/9")))
    with pytest.raises(StoreError, match=r"manifest.json: unreadable store manifest: expected format "
                                         r"'bore-store-manifest/2', got 'bore-store-manifest/9' \(written by a newer") as e:
        Store(root).query("SELECT count(*) FROM runs")
    assert "\n" not in str(e.value)
