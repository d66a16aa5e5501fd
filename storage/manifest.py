"""The manifest: THE committed state of a store, the same document for both backends (docs/storage.md).

``manifest.json`` in the folder store, ``_manifest.json`` on S3 (``bore-store-manifest/2``), replaced
whole by every commit: in the folder store by a rename under the writer lock, on S3 by a conditional
PUT (storage/objectstore.py). A commit is a compare-and-swap of this one document::

    {"format": "bore-store-manifest/2", "generation": 12, "commit": "<version>",
     "runs": {"L01-000600-a": {"launcher_id": "L01", "shot_count": 600,
                               "path": "runs/launcher_id=L01/shot_count=600/run_id=L01-000600-a/v=<version>",
                               "files": ["config.json", "deviation.parquet", ...]}},
     "fleet": {"L01": {"version": "<version>",
                       "files": {"wear_trends": "fleet/launcher_id=L01/v=<version>/wear_trends.parquet", ...,
                                 "_refresh": "fleet/launcher_id=L01/v=<version>/_refresh.bin"}}},
     "retired": [{"path": "runs/.../v=<older version>", "since": 1767225600.0}]}

Paths are relative to the store's root, ``/``-separated; ids are the exact text (JSON strings). Every
path names a write-once object: nothing a manifest names is ever overwritten. Fleet results are
partitioned by launcher (one entry each, ``version`` changes with every write of it); names starting
with ``_`` are a launcher's private files (the incremental refresh's carry), not views. ``retired``
lists what commits replaced, kept ``grace_s`` seconds for readers still on an older manifest (a
launcher's private files are deleted at once: no reader reads them).

**Changes are operations, not results.** A writer stages its new objects, then describes its change
as operations (:class:`AddRun`, :class:`DropRun`, :class:`PutFleet`) that :meth:`Changes.apply`
replays on whatever manifest the commit replaces. The rules are checked there, against exactly that
manifest: "a run_id is one run" (``check_move``), and a fleet write's ``expect`` (the launcher's entry
version the writer computed from; another write in between is a :class:`FleetConflict`). A writer
that loses the compare-and-swap replays its operations on the new manifest and tries again.

**Older documents.** ``bore-store-manifest/1`` (one fleet file per dataset holding every launcher) and
stores without a manifest (:func:`legacy_manifest`) are read as they are, their fleet files under the
pseudo-launcher :data:`LEGACY_FLEET`; the first writer splits those files by launcher
(``BoreStore._split_legacy_fleet``) in its commit.
"""
from __future__ import annotations

import copy
import hashlib
import json
import os
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from analytics.errors import StoreError

from .layout import check_move

__all__ = ["FORMAT", "MANIFEST", "LEGACY_FLEET", "AddRun", "Changes", "DropRun", "FleetConflict", "Manifest",
           "PutFleet", "ReplaceLegacyFleet", "legacy_manifest", "legacy_origin", "new_version"]

FORMAT = "bore-store-manifest/2"
_V1 = "bore-store-manifest/1"
MANIFEST = "manifest.json"
#: The fleet entry of files written before the fleet was partitioned: each holds every launcher.
LEGACY_FLEET = ""


def new_version() -> str:
    """A new version name: UTC nanoseconds (20 digits) and 12 random hex digits, sorting by time."""
    return f"{time.time_ns():020d}-{uuid.uuid4().hex[:12]}"


class FleetConflict(StoreError):
    """A fleet write was computed from a launcher's entry that another write replaced meanwhile."""


@dataclass(frozen=True)
class Manifest:
    """One committed state of a store (see the module docstring)."""
    generation: int = 0
    commit: str = ""
    runs: dict = field(default_factory=dict)      # run_id -> {"launcher_id", "shot_count", "path", "files"}
    fleet: dict = field(default_factory=dict)     # launcher_id -> {"version", "files": {name: path}}
    retired: list = field(default_factory=list)   # [{"path", "since"}]

    def referenced(self) -> set[str]:
        """Every path the manifest names (current and retired)."""
        return ({r["path"] for r in self.runs.values()} | {p for e in self.fleet.values() for p in e["files"].values()}
                | {r["path"] for r in self.retired})

    def dumps(self) -> bytes:
        return (json.dumps({"format": FORMAT, "generation": self.generation, "commit": self.commit,
                            "runs": self.runs, "fleet": self.fleet, "retired": self.retired},
                           ensure_ascii=False, separators=(",", ":")) + "\n").encode("utf-8")

    @classmethod
    def loads(cls, raw: bytes, where: str) -> "Manifest":
        try:
            doc = json.loads(raw)
            fmt = doc.get("format")
            if fmt not in (FORMAT, _V1):
                raise ValueError(f"expected format {FORMAT!r}, got {fmt!r} (written by a newer bore?)")
            fleet = dict(doc["fleet"])
            if fmt == _V1:  # one file per dataset, every launcher in it
                fleet = {LEGACY_FLEET: {"version": "v1", "files": dict(fleet)}} if fleet else {}
            for entry in fleet.values():
                if not isinstance(entry.get("files"), dict):
                    raise ValueError("a fleet entry without its files")
            return cls(int(doc["generation"]), str(doc["commit"]), dict(doc["runs"]), fleet, list(doc["retired"]))
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise StoreError(f"unreadable store manifest: {exc}", file=where) from None


# ---------------------------------------------------------------------------- operations
@dataclass
class AddRun:
    """Make the version at ``path`` (files ``files``) the run's current one, if the rule allows."""
    run_id: str
    launcher_id: str
    shot_count: int
    path: str
    files: list
    allow_move: bool = False

    def apply(self, runs: dict, fleet: dict, retire: list) -> None:
        old = runs.get(self.run_id)
        check_move(old["launcher_id"] if old else None, self.run_id, self.launcher_id, self.allow_move)
        if old is not None:
            retire.append(old["path"])
        runs[self.run_id] = {"launcher_id": self.launcher_id, "shot_count": int(self.shot_count),
                             "path": self.path, "files": sorted(self.files)}


@dataclass
class DropRun:
    """Remove a run; ``present`` says whether the manifest it was applied to had it."""
    run_id: str
    present: bool = False

    def apply(self, runs: dict, fleet: dict, retire: list) -> None:
        old = runs.pop(self.run_id, None)
        self.present = old is not None
        if old is not None:
            retire.append(old["path"])


@dataclass
class PutFleet:
    """Replace the files ``files`` (name -> path) of a launcher's fleet entry, keeping its others.
    ``expect``: the entry version the files were computed from (None: whatever it is now; "": none)."""
    launcher_id: str
    files: dict
    version: str
    expect: str | None = None

    def apply(self, runs: dict, fleet: dict, retire: list) -> None:
        old = fleet.get(self.launcher_id)
        if self.expect is not None and (old["version"] if old else "") != self.expect:
            raise FleetConflict(f"launcher {self.launcher_id}: its fleet results were written by another refresh "
                                f"meanwhile (version {old['version'] if old else None}, expected {self.expect or None})")
        files = dict(old["files"]) if old else {}
        for name, path in self.files.items():
            if name in files and files[name] != path:
                retire.append(files[name])
            files[name] = path
        fleet[self.launcher_id] = {"version": self.version, "files": files}


@dataclass
class ReplaceLegacyFleet:
    """Replace the old layout's fleet files (every launcher in one file) by per-launcher ones:
    ``entries`` launcher -> {name: path}. A no-op when the manifest no longer has ``legacy`` (another
    writer split them first); ``applied`` says which."""
    legacy: dict
    entries: dict
    version: str
    applied: bool = False

    def apply(self, runs: dict, fleet: dict, retire: list) -> None:
        self.applied = fleet.get(LEGACY_FLEET) == self.legacy
        if not self.applied:
            return
        del fleet[LEGACY_FLEET]
        retire.extend(self.legacy["files"].values())
        for lid, files in self.entries.items():
            old = fleet.get(lid)
            merged = dict(old["files"]) if old else {}
            merged.update({k: v for k, v in files.items() if k not in merged})  # a newer write wins
            fleet[lid] = {"version": old["version"] if old else self.version, "files": merged}


class Changes:
    """What one transaction changes: the objects it staged (paths relative to the root) and the
    operations to replay on the manifest its commit replaces."""

    def __init__(self):
        self.ops: list = []
        self.staged: list[str] = []   # the objects (S3) or version folders (folder store) written
        self.dirs: list = []          # folders the folder store created (their parents are fsynced)
        self.intents: list = []       # the folder store's intent files of this transaction
        self.force = False            # commit even without operations (vacuum: expire retired versions)

    @property
    def changed(self) -> bool:
        return bool(self.ops) or self.force

    def apply(self, base: Manifest, grace_s: float, now: float | None = None) -> tuple[Manifest, list[str]]:
        """The manifest after the operations on ``base`` (raises their refusals), and the retired paths
        whose grace period is over (the caller deletes them once the commit is in)."""
        now = time.time() if now is None else now
        runs, fleet, retire = dict(base.runs), copy.deepcopy(base.fleet), []
        for op in self.ops:
            op.apply(runs, fleet, retire)
        expired = [r for r in base.retired if now - float(r["since"]) > grace_s]
        live = {r["path"] for r in runs.values()} | {p for e in fleet.values() for p in e["files"].values()}
        retire = [p for p in retire if p not in live]
        # a launcher's private files are read by its next refresh only, never by a view: no grace
        private = [p for p in retire if p.rsplit("/", 1)[-1].startswith("_")]
        retired = [r for r in base.retired if r not in expired] + [{"path": p, "since": now} for p in retire
                                                                   if p not in private]
        new = Manifest(base.generation + 1, new_version(), runs, fleet, retired)
        return new, [r["path"] for r in expired if r["path"] not in live] + private


# ---------------------------------------------------------------------------- stores without a manifest
def _run_ids(folder: Path) -> tuple[str, str, int] | None:
    import pyarrow.parquet as pq  # only a store of the old layout (no manifest) needs it

    try:
        row = pq.read_table(folder / "runs.parquet", columns=["run_id", "launcher_id", "shot_count"]).slice(0, 1)
        rec = row.to_pylist()[0]
        return rec["run_id"], rec["launcher_id"], int(rec["shot_count"])
    except (OSError, IndexError, KeyError, ValueError, TypeError):
        return None


def legacy_origin(root: Path, entry: Path) -> Path | None:
    """Where the run folder in ``.trash/<entry>/data`` came from (the old layout's crash record):
    the last four parts of the recorded path (``runs/launcher_id=../shot_count=../run_id=..``), below
    ``root`` (so a store moved since still finds it)."""
    try:
        parts = Path(json.loads((entry / "origin.json").read_text())["path"]).parts[-4:]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    return root.joinpath(*parts) if len(parts) == 4 and parts[0] == "runs" else None


def _orphaned(origin: Path | None) -> bool:
    return origin is not None and not origin.exists()


def legacy_manifest(root: Path) -> Manifest:
    """The state of a folder store without ``manifest.json``: its run folders, ids read from the data,
    and the run folders an interrupted replace of the old layout left in ``.trash/`` when the run is not
    in ``runs/`` (the old layout's recovery put those back). Generation 0: nothing committed yet."""
    folders = [p for p in sorted((root / "runs").glob("*/*/*")) if (p / "runs.parquet").is_file()]
    trash = root / ".trash"
    leftovers = [e / "data" for e in (sorted(trash.iterdir()) if trash.is_dir() else [])
                 if (e / "data" / "runs.parquet").is_file() and _orphaned(legacy_origin(root, e))]
    runs: dict = {}
    for folder in folders + leftovers:
        ids = _run_ids(folder)
        if ids is None or ids[0] in runs:
            continue
        run_id, launcher_id, shot_count = ids
        runs[run_id] = {"launcher_id": launcher_id, "shot_count": shot_count,
                        "path": folder.relative_to(root).as_posix(),
                        "files": sorted(f.name for f in folder.iterdir() if f.is_file())}
    files = {p.stem: p.relative_to(root).as_posix() for p in sorted((root / "fleet").glob("*.parquet"))} \
        if (root / "fleet").is_dir() else {}
    fleet = {LEGACY_FLEET: {"version": "legacy", "files": files}} if files else {}
    paths = [r["path"] for r in runs.values()] + list(files.values())
    stamp = repr([(p, os.stat(root / p).st_mtime_ns) for p in paths])
    return Manifest(0, "legacy-" + hashlib.sha256(stamp.encode()).hexdigest()[:16], runs, fleet, [])
