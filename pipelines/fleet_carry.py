"""What a launcher's fleet refresh carries to the next one: its private fleet file ``_refresh``
(storage/fleet.py), written with its fleet datasets in one commit, so that the refresh after one new
run reads that run and its predecessor, not every stored run (pipelines/fleet_fold.py).

- per run (:class:`RunSummary`, kept while the run's stored version is the one summarised): its
  inspection-order keys and ``ingested_at`` (what the refresh covered), its epoch key, what the
  trends and alerts need (region summaries, straightness extremes and where they are), and, once
  computed on its epoch's grid, its events, scanned span, regions and per-region extreme cells;
- per comparable epoch (:class:`EpochCarry`): the runs folded in order, the grid step, where its
  trends start (the last maintenance), and for the current epoch the wear-rate map's running sums
  (``analytics.zgrid.RateSums``);
- where event alerts point (the frame nearest to a z, per run), and the counts of the refresh.

One file: a NumPy ``.npz`` with the JSON document (``doc``) and the sums' arrays. Anything it does not
fit (another format, another fleet configuration) is ignored: the refresh is then done in full.
"""
from __future__ import annotations

import hashlib
import io
import json
from dataclasses import dataclass, field, fields

import numpy as np

from analytics.boresize import SIZE_METRICS
from analytics.zgrid import RateSums

from .epochs import profile_sha256

__all__ = ["CARRY_FORMAT", "Carry", "EpochCarry", "RunSummary", "config_hash", "cover", "order_key",
           "summarise_run", "SUMMARY_METRICS"]

CARRY_FORMAT = "bore-refresh-carry/2"  # 2: RunSummary.u95 (issue 18 item 5)
SUMMARY_METRICS = ("mean_um", "p01_um", "p99_um", "min_um", "max_um")
STRAIGHTNESS = (("max_abs_side_um", "side_um"), ("max_abs_arch_um", "arch_um"))


@dataclass
class RunSummary:
    """One run as the refresh needs it (module docstring); ``obs`` maps ``region|metric`` to its value."""
    run_id: str
    location: str
    shot_count: int
    started_us: int | None
    ingested_us: int | None
    step_mm: float | None
    bin_mm: float
    profile_name: str | None
    sha: str
    obs: dict
    bows: list | None = None          # side frame, side z, arch frame, arch z (largest |side|, |arch|)
    # on the epoch's grid (None until folded)
    grid_step_mm: float | None = None
    events: list | None = None        # analytics.events.Event fields
    span: list | None = None
    regions: list | None = None
    extremes: dict | None = None      # region -> hi frame, z, s, lo frame, z, s
    # region|metric -> [u95 of the value or None, its systematic part or None] (analytics.uncertainty;
    # absent for runs stored without them)
    u95: dict | None = None
    sizes: dict | None = None         # bore size metric -> frame, z, s of its extreme cell (analytics.boresize)

    @property
    def epoch_key(self) -> tuple[str, float]:
        return self.sha, float(self.bin_mm or 1.0)

    def as_run(self) -> dict:
        """The run as the fleet code's run dicts have it."""
        return {"run_id": self.run_id, "shot_count": self.shot_count, "step_mm": self.step_mm}


def order_key(s: RunSummary):
    """Inspection order: shot count, start time (none last), run id."""
    return s.shot_count, s.started_us is None, s.started_us or 0, s.run_id


def cover(summaries: list[RunSummary]) -> dict:
    """What a refresh of these runs covers: the count, the fingerprint and the last run, exactly as
    ``storage.fleet.RUNS_FINGERPRINT_SQL`` computes them over the ``runs`` view (the refresh state's
    ``runs_fingerprint`` is compared with that view's: they must be the same text)."""
    if not summaries:
        return {"n_runs": 0, "runs_fingerprint": "", "last_run_id": None}
    text = ",".join(f"{s.run_id}@{'' if s.ingested_us is None else s.ingested_us}"
                    for s in sorted(summaries, key=lambda s: s.run_id.encode("utf-8")))
    return {"n_runs": len(summaries), "runs_fingerprint": hashlib.md5(text.encode("utf-8")).hexdigest(),
            "last_run_id": max(summaries, key=order_key).run_id}


def _first(table, col):
    v = table.column(col)[0].as_py() if table.num_rows else None
    return v


def summarise_run(store, run_id: str, location: str, entry=None) -> RunSummary:
    """Read what the refresh needs of one stored run (its small files: runs, region summary,
    straightness, size summary, profile); ``entry`` its ``storage.base.RunEntry`` (None: looked up)."""
    import pyarrow as pa

    runs = store.read_run_table(run_id, "runs", ["shot_count", "started_at", "ingested_at", "step_mm", "bin_mm",
                                                "profile_name"])
    us = {c: _first(runs.set_column(runs.schema.get_field_index(c), c, runs.column(c).cast(pa.int64())), c)
          for c in ("started_at", "ingested_at")}
    rs = store.read_run_table(run_id, "region_summary").to_pydict()
    obs, u95 = {}, {}
    for i, region in enumerate(rs["region"]):
        sys = (rs.get("systematic_u95_um") or [None] * (i + 1))[i]
        for m in SUMMARY_METRICS:
            v = rs[m][i]
            obs[f"{region}|{m}"] = float("nan") if v is None else float(v)
            # the mean's u95; a percentile's or an extreme's is its cells' (median cell u95)
            total = (rs.get("mean_u95_um" if m == "mean_um" else "cell_u95_um") or [None] * (i + 1))[i]
            if sys is not None or total is not None:
                u95[f"{region}|{m}"] = [total, sys]
    st = store.read_run_table(run_id, "straightness")
    st = st.select([c for c in ("frame", "z_mm", "side_um", "arch_um", "side_u95_um", "arch_u95_um")
                    if c in st.column_names])
    bows = None
    if st.num_rows:
        for metric, col in STRAIGHTNESS:  # as SQL's max(abs(x)): nulls left out, a NaN wins
            v = st.column(col).drop_null().to_numpy().astype(float)
            obs[f"bore|{metric}"] = float(np.max(np.abs(v))) if v.size else float("nan")
        side, arch = (np.asarray(st.column(c).to_numpy(zero_copy_only=False), float) for c in ("side_um", "arch_um"))
        ok = np.flatnonzero(np.isfinite(side) & np.isfinite(arch))
        if ok.size:
            frame, z = st.column("frame").to_numpy(zero_copy_only=False), st.column("z_mm").to_numpy(zero_copy_only=False)
            i, j = ok[np.argmax(np.abs(side[ok]))], ok[np.argmax(np.abs(arch[ok]))]
            bows = [int(frame[i]), float(z[i]), int(frame[j]), float(z[j])]
            for (metric, col), k in zip(STRAIGHTNESS, (i, j)):  # the largest bow's own u95
                if f"{col[:-3]}_u95_um" in st.column_names:
                    v = st.column(f"{col[:-3]}_u95_um")[int(k)].as_py()
                    if v is not None and np.isfinite(v):
                        u95[f"bore|{metric}"] = [float(v), None]
    sizes = _size_obs(store, run_id, obs, entry or store.state().runs.get(run_id))
    sha = profile_sha256(json.loads(store.read_run_bytes(run_id, "profile.json")))
    return RunSummary(run_id, str(location), int(_first(runs, "shot_count")), us["started_at"], us["ingested_at"],
                      _first(runs, "step_mm"), float(_first(runs, "bin_mm") or 1.0), _first(runs, "profile_name"),
                      sha, obs, bows, u95=u95 or None, sizes=sizes)


def _size_obs(store, run_id: str, obs: dict, entry) -> dict | None:
    """The run's bore size metrics (``analytics.boresize.SIZE_METRICS``, region ``bore``) into ``obs``,
    and where each one's extreme cell is; None for a run stored before the sizes were (no file)."""
    if entry is None or not entry.has("size_summary.parquet"):
        return None
    t = store.read_run_table(run_id, "size_summary").to_pylist()
    if not t:
        return None
    by = {r["measure"]: r for r in t}
    where = {}
    for metric, (measure, col) in SIZE_METRICS.items():
        r = by.get(measure)
        v = None if r is None else r[col]
        obs[f"bore|{metric}"] = float("nan") if v is None else float(v)
        if r is not None:
            side = "min" if col == "p05_dev_um" else "max"
            where[metric] = [r[f"{side}_frame"], r[f"{side}_z_mm"], r[f"{side}_s_mm"]]
    return where


@dataclass
class EpochCarry:
    """One comparable epoch as the last refresh left it (module docstring)."""
    key: list                # [profile sha256, bin_mm]
    step_mm: float
    run_ids: list            # its runs, in inspection order, all folded
    start: int               # index (in run_ids) of the first run since the last maintenance
    sums: RateSums | None = None  # the current epoch's wear-rate sums over run_ids[start:]


def config_hash(config) -> str:
    """A fleet configuration's identity (a carry made under another one is not used)."""
    return hashlib.sha256(repr(config).encode()).hexdigest()[:16]


@dataclass
class Carry:
    """Everything a launcher's next refresh starts from (module docstring)."""
    config: str
    runs: list = field(default_factory=list)       # RunSummary, inspection order
    epochs: list = field(default_factory=list)     # EpochCarry
    located: dict = field(default_factory=dict)    # run_id -> {repr(z_mm): frame}
    counts: dict = field(default_factory=dict)

    def dumps(self) -> bytes:
        arrays, eps = {}, []
        for i, ep in enumerate(self.epochs):
            d = {"key": ep.key, "step_mm": ep.step_mm, "run_ids": ep.run_ids, "start": ep.start, "sums": None}
            if ep.sums is not None and ep.sums.n is not None:
                d["sums"] = {"step_mm": ep.sums.step_mm, "x0": ep.sums.x0, "k0": ep.sums.k0,
                             "s_mm": np.asarray(ep.sums.s_mm, float).tolist()}
                arrays.update({f"e{i}_{n}": getattr(ep.sums, n) for n in RateSums.ARRAYS})
            eps.append(d)
        doc = {"format": CARRY_FORMAT, "config": self.config, "runs": [dict(s.__dict__) for s in self.runs],
               "epochs": eps, "located": self.located, "counts": self.counts}
        buf = io.BytesIO()
        np.savez(buf, doc=np.frombuffer(json.dumps(doc).encode("utf-8"), np.uint8), **arrays)
        return buf.getvalue()

    @classmethod
    def loads(cls, raw: bytes | None, config: str) -> "Carry | None":
        """The carry in ``raw``, or None when there is none or it does not fit ``config``."""
        if not raw:
            return None
        try:
            npz = np.load(io.BytesIO(raw), allow_pickle=False)
            doc = json.loads(npz["doc"].tobytes().decode("utf-8"))
            if doc.get("format") != CARRY_FORMAT or doc.get("config") != config:
                return None
            names = {f.name for f in fields(RunSummary)}
            runs = [RunSummary(**{k: v for k, v in r.items() if k in names}) for r in doc["runs"]]
            eps = []
            for i, e in enumerate(doc["epochs"]):
                sums = None
                if e.get("sums"):
                    sm = e["sums"]
                    sums = RateSums(sm["step_mm"], np.asarray(sm["s_mm"], float), sm["x0"], sm["k0"],
                                    *(npz[f"e{i}_{n}"] for n in RateSums.ARRAYS))
                eps.append(EpochCarry(list(e["key"]), e["step_mm"], list(e["run_ids"]), int(e["start"]), sums))
            return cls(config, runs, eps, dict(doc.get("located", {})), dict(doc.get("counts", {})))
        except (OSError, ValueError, KeyError, TypeError) as exc:  # unreadable: a full refresh instead
            del exc
            return None
