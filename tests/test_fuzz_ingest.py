"""A seeded fuzz test of the door (issue 11): variants of one valid small run -- byte flips and
truncations of each Parquet file (as this project writes them, with page checksums, and as a plain
writer would, uncompressed and unchecksummed), wrong types and extreme values in every run.json
field, broken profiles -- each ingested into a store holding another run.

Each outcome is classified: ``ingested`` (stored, the other run untouched), ``refused`` (one line
naming a file of the run, or a blocking check, and the store unchanged), ``stored_then_error``,
``unexpected`` (a reason that is not such a line: "unexpected ...", several lines, no file) or
``traceback`` (an exception out of the ingest). The last three must not happen.

``make test`` runs every fourth variant (each kind of variant is among them); the soak (``make
test-soak``) runs them all."""
from __future__ import annotations

import collections
import copy
import hashlib
import json
import os
import shutil
from pathlib import Path

import numpy as np
import pyarrow.parquet as pq
import pytest

from sensors.simulator import ScanConfig, save_run, simulate_run
from storage.catalog import Catalog
from storage.store import Store
from tests.helpers import ingest, ingest_ok, scale_profile

SEED = 20261201
FILES = ("run.json", "profile.json", "frames.parquet", "points.parquet", "DONE")

EXTREMES = [None, True, False, "", "x", "9" * 5000, [], {}, [1, 2], -1, 0, 1, -1e308, 1e308, 1e-300, 2**63, 10**30,
            -(2**63), 12.5, float("nan"), float("inf"), "2026-12-01T08:00:00Z", "\x00", "Ω" * 65]
RUN_FIELDS = ["format", "run_id", "launcher_id", "shot_count", "started_at", "profile", "trolley", "trolley.id",
              "trolley.wheelbase_mm", "trolley.step_mm", "trolley.reflector_to_laser_plane_mm", "range_offset_mm",
              "notes"]


def _snapshot(root) -> dict:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest() for p in sorted(root.rglob("*"))
            if p.is_file() and ".lock" not in p.name and not p.name.startswith("catalog.sqlite")}


def _kept(snap: dict) -> dict:
    return {k: v for k, v in snap.items() if "kept-run" in k}


# ---------------------------------------------------------------------------- variants
def _flip(path, rng, n_bytes):
    data = bytearray(path.read_bytes())
    for i in rng.integers(0, len(data), n_bytes):
        data[i] ^= int(rng.integers(1, 256))
    path.write_bytes(bytes(data))


def _plain(path):
    """Rewrite a Parquet file as a plain writer would: no compression, no dictionary, no checksums."""
    pq.write_table(pq.read_table(path), path, compression="none", use_dictionary=False)


def _truncate(path, rng):
    data = path.read_bytes()
    path.write_bytes(data[:int(rng.integers(0, len(data)))])


def _set_field(run, dotted, value):
    meta = json.loads((run / "run.json").read_text())
    node, *rest = dotted.split(".")
    if rest:
        if not isinstance(meta.get(node), dict):
            meta[node] = {}
        meta[node][rest[0]] = value
    else:
        meta[node] = value
    (run / "run.json").write_text(json.dumps(meta))


def _profile_variants(doc, rng):
    """Broken profiles: each a function of a fresh copy of the profile document."""
    def seg(i, **kw):
        def fn(d):
            d["segments"][i].update(kw)
        return fn

    out = {
        "drop a segment": lambda d: d["segments"].pop(1),
        "reversed (clockwise)": lambda d: d["segments"].reverse(),
        "two upper rails": seg(2, region="upper_rail"),
        "arc radius 0": seg(0, radius=0),
        "arc radius -60": seg(0, radius=-60),
        "arc radius 1e308": seg(0, radius=1e308),
        "arc radius string": seg(0, radius="60"),
        "arc sweep 360": seg(0, end_deg=doc["segments"][0]["start_deg"] + 360),
        "line to itself": seg(1, end=doc["segments"][1]["start"]),
        "type circle": seg(1, type="circle"),
        "start not a point": seg(1, start=[1, 2, 3]),
        "start NaN": seg(1, start=[float("nan"), 0]),
        "segments not a list": lambda d: d.update(segments={"a": 1}),
        "no segments": lambda d: d.update(segments=[]),
        "units inch": lambda d: d.update(units="inch"),
        "format v2": lambda d: d.update(format="bore-profile/2"),
        "scaled 1e6": scale_profile(1e6),
        "scaled 1e-3": scale_profile(1e-3),
        "scaled 0.1": scale_profile(0.1),
        "scaled 2": scale_profile(2.0),
        "not an object": lambda d: d.clear() or d.update({"x": [1]}),
    }
    for k in range(6):
        i = int(rng.integers(0, len(doc["segments"])))
        key = "center" if doc["segments"][i]["type"] == "arc" else "end"
        delta = float(rng.normal(0, 10))
        out[f"moved point {k}"] = seg(i, **{key: [v + delta for v in doc["segments"][i][key]]})
    return out


def variants(run_dir, rng):
    """(name, mutate(run)) for every variant, in a fixed order."""
    out = []
    for name in ("frames.parquet", "points.parquet"):
        for k in range(12):
            out.append((f"{name}: flip {k}", lambda r, n=name, k=k: _flip(r / n, np.random.default_rng([SEED, k, len(n)]),
                                                                          1 + k % 4)))
        for k in range(8):
            out.append((f"{name}: plain, flip {k}",
                        lambda r, n=name, k=k: (_plain(r / n), _flip(r / n, np.random.default_rng([SEED, k, 7]), 1 + k))))
        for k in range(6):
            out.append((f"{name}: truncated {k}", lambda r, n=name, k=k: _truncate(r / n, np.random.default_rng([SEED, k]))))
    for field in RUN_FIELDS:
        picks = rng.choice(len(EXTREMES), 5, replace=False)
        for i in picks:
            v = EXTREMES[int(i)]
            out.append((f"run.json {field} = {v!r:.30}", lambda r, f=field, v=v: _set_field(r, f, copy.deepcopy(v))))
    out.append(("run.json nested 100,000 deep", lambda r: (r / "run.json").write_text("[" * 100_000 + "]" * 100_000)))
    out.append(("run.json a JSON list", lambda r: (r / "run.json").write_text("[1, 2]")))
    out.append(("run.json binary", lambda r: (r / "run.json").write_bytes(bytes(range(256)))))
    out.append(("run.json 2 MB", lambda r: _set_field(r, "notes", "n" * 2_000_000)))
    out.append(("profile.json a directory", lambda r: ((r / "profile.json").unlink(), (r / "profile.json").mkdir())))
    doc = json.loads((run_dir / "profile.json").read_text())
    for name, fn in _profile_variants(doc, rng).items():
        def mutate(r, fn=fn):
            d = json.loads((r / "profile.json").read_text())
            fn(d)
            (r / "profile.json").write_text(json.dumps(d))
        out.append((f"profile: {name}", mutate))
    return out


# ---------------------------------------------------------------------------- the test
def classify(report, before: dict, after: dict) -> str:
    if report.ok:
        return "ingested" if _kept(after) == _kept(before) else "stored_then_error"
    if after != before:
        return "stored_then_error"
    reason = report.reason or ""
    one_line = "\n" not in reason and not reason.startswith(("unexpected", "interrupted")) and report.traceback is None
    named = any(f in reason for f in FILES) or reason.startswith("check ")
    return "refused" if one_line and named else "unexpected"


def _fuzz(tmp_path, launcher, every: int):
    """Ingest every ``every``-th variant; the outcomes must be ingested or refused in one line."""
    sim = simulate_run(launcher, 300, np.random.default_rng(SEED), ScanConfig(n_frames=24, points_per_frame=600))
    base = tmp_path / "base" / "L01-000300-a"
    save_run(sim, base)
    kept = tmp_path / "kept" / "kept-run"
    shutil.copytree(base, kept)
    _set_field(kept, "run_id", "kept-run")
    store = Store(tmp_path / "store")
    ingest_ok(kept, store)
    kept_row = [r for r in Catalog(store_root=store.root).runs() if r["run_id"] == "kept-run"]

    rng = np.random.default_rng(SEED)
    cases = variants(base, rng)
    assert len(cases) >= 100
    cases = cases[::every]
    outcome, examples = collections.Counter(), collections.defaultdict(list)
    for i, (name, mutate) in enumerate(cases):
        run = tmp_path / "v" / f"{i:03d}" / "L01-000300-a"
        shutil.copytree(base, run)
        mutate(run)
        before = _snapshot(store.root)
        try:
            report = ingest(run, store)
        except Exception as exc:  # noqa: BLE001 - the class under test
            outcome["traceback"] += 1
            examples["traceback"].append(f"{name}: {type(exc).__name__}: {exc}")
            continue
        after = _snapshot(store.root)
        cls = classify(report, before, after)
        outcome[cls] += 1
        examples[cls].append(f"{name}: {report.reason}")
    print("\nfuzz outcomes:", dict(outcome), "of", len(cases))
    if os.environ.get("BORE_FUZZ_LOG"):
        Path(os.environ["BORE_FUZZ_LOG"]).write_text(json.dumps(examples, indent=1))
    for cls in ("stored_then_error", "unexpected", "traceback"):
        assert outcome[cls] == 0, f"{cls}: {examples[cls][:5]}"
    assert outcome["refused"] >= len(cases) // 2 and outcome["ingested"] >= max(1, 5 // every), dict(outcome)
    assert [r for r in Catalog(store_root=store.root).runs() if r["run_id"] == "kept-run"] == kept_row


@pytest.mark.e2e  # a store end to end
def test_a_sample_of_fuzzed_runs_is_ingested_or_refused_in_one_line(tmp_path, launcher):
    _fuzz(tmp_path, launcher, every=4)


@pytest.mark.soak
def test_fuzzed_runs_are_ingested_or_refused_in_one_line(tmp_path, launcher):
    _fuzz(tmp_path, launcher, every=1)
