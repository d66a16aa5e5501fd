"""The folder store's manifest: which version of every run, and of every fleet dataset, is current.

``STORE/manifest.json`` (``bore-store-manifest/1``) is the one file a commit replaces (temp file,
fsync, rename: readers read the old or the new one whole)::

    {"format": "bore-store-manifest/1", "generation": 12, "commit": "<version>",
     "runs": {"L01-000600-a": {"launcher_id": "L01", "shot_count": 600,
                               "path": "runs/launcher_id=L01/shot_count=600/run_id=L01-000600-a/v=<version>",
                               "files": ["config.json", "deviation.parquet", ...]}},
     "fleet": {"wear_trends": "fleet/wear_trends/<version>.parquet", ...},
     "retired": [{"path": "runs/.../v=<older version>", "since": 1767225600.0}]}

Paths are relative to the store's root, ``/``-separated; ids are the exact text (JSON strings).
``retired`` lists versions replaced or deleted, kept ``Store.grace_s`` seconds for readers still on an
older manifest, then removed by a later writer.

A store written before the manifest existed (``runs/launcher_id=../shot_count=../run_id=../`` holding
the files, ``fleet/<name>.parquet``) is read by :func:`legacy_manifest`: every run folder found, its
ids read from its ``runs.parquet`` (never decoded from the folder name, which an older, lossy encoding
made). The store's first writer commits that as generation 1; the old folders stay where they are.
"""
from __future__ import annotations

import hashlib
import json
import os
import time
import uuid
from dataclasses import dataclass, field
from pathlib import Path

from analytics.errors import StoreError

from .base import check_move, run_key

__all__ = ["FORMAT", "MANIFEST", "Changes", "Manifest", "legacy_manifest", "legacy_origin", "new_version"]

FORMAT = "bore-store-manifest/1"
MANIFEST = "manifest.json"


def new_version() -> str:
    """A new version name: UTC nanoseconds (20 digits) and 12 random hex digits, sorting by time."""
    return f"{time.time_ns():020d}-{uuid.uuid4().hex[:12]}"


@dataclass(frozen=True)
class Manifest:
    """One committed state of a folder store (see the module docstring)."""
    generation: int = 0
    commit: str = ""
    runs: dict = field(default_factory=dict)      # run_id -> {"launcher_id", "shot_count", "path", "files"}
    fleet: dict = field(default_factory=dict)     # dataset -> path
    retired: list = field(default_factory=list)   # [{"path", "since"}]

    def referenced(self) -> set[str]:
        """Every path the manifest names (current and retired)."""
        return ({r["path"] for r in self.runs.values()} | set(self.fleet.values())
                | {r["path"] for r in self.retired})

    def dumps(self) -> bytes:
        return (json.dumps({"format": FORMAT, "generation": self.generation, "commit": self.commit,
                            "runs": self.runs, "fleet": self.fleet, "retired": self.retired},
                           ensure_ascii=False, separators=(",", ":")) + "\n").encode("utf-8")

    @classmethod
    def loads(cls, raw: bytes, where: str) -> "Manifest":
        try:
            doc = json.loads(raw)
            if doc.get("format") != FORMAT:
                raise ValueError(f"expected format {FORMAT!r}, got {doc.get('format')!r}")
            return cls(int(doc["generation"]), str(doc["commit"]), dict(doc["runs"]), dict(doc["fleet"]),
                       list(doc["retired"]))
        except (ValueError, KeyError, TypeError, AttributeError) as exc:
            raise StoreError(f"unreadable store manifest: {exc}", file=where) from None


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
    """The state of a store without ``manifest.json``: its run folders, ids read from the data, and
    the run folders an interrupted replace of the old layout left in ``.trash/`` when the run is not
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
    fleet = {p.stem: p.relative_to(root).as_posix() for p in sorted((root / "fleet").glob("*.parquet"))} \
        if (root / "fleet").is_dir() else {}
    paths = [r["path"] for r in runs.values()] + list(fleet.values())
    stamp = repr([(p, os.stat(root / p).st_mtime_ns) for p in paths])
    return Manifest(0, "legacy-" + hashlib.sha256(stamp.encode()).hexdigest()[:16], runs, fleet, [])


class Changes:
    """What one transaction of the folder store changes (``storage.store.Store._transaction``): a copy
    of ``base``'s runs and fleet, the versions it retires, the intents it recorded. Every new file
    goes to a new path, recorded in an intent (``.staging/<version>.intent``) BEFORE it is created."""

    def __init__(self, root: Path, base: Manifest):
        self.root, self.base = root, base
        self.runs, self.fleet = dict(base.runs), dict(base.fleet)
        self.retire: list[str] = []
        self.intents: list[Path] = []
        self.changed = False

    def _intend(self, version: str, rel: str) -> Path:
        intent = self.root / ".staging" / f"{version}.intent"
        intent.write_bytes((rel + "\n").encode("utf-8"))  # one small write: whole or absent after a kill
        self.intents.append(intent)
        return self.root / rel

    def add_run(self, run_id: str, launcher_id: str, shot_count: int, objects, allow_move: bool) -> Path:
        """Write a new version of a run (``objects``: file name, content) and make it current."""
        old = self.runs.get(run_id)
        check_move(old["launcher_id"] if old else None, run_id, launcher_id, allow_move)
        version = new_version()
        rel = f"{run_key(launcher_id, shot_count, run_id)}/v={version}"
        folder = self._intend(version, rel)
        folder.mkdir(parents=True)
        names = []
        for name, data in objects:
            (folder / name).write_bytes(data)
            names.append(name)
        if old is not None:
            self.retire.append(old["path"])
        self.runs[run_id] = {"launcher_id": launcher_id, "shot_count": int(shot_count), "path": rel,
                             "files": sorted(names)}
        self.changed = True
        return folder

    def drop_run(self, run_id: str) -> bool:
        old = self.runs.pop(run_id, None)
        if old is not None:
            self.retire.append(old["path"])
            self.changed = True
        return old is not None

    def put_fleet(self, name: str, data: bytes) -> None:
        """A new version of fleet dataset ``name``, made current."""
        version = new_version()
        rel = f"fleet/{name}/{version}.parquet"
        path = self._intend(version, rel)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(data)
        if name in self.fleet:
            self.retire.append(self.fleet[name])
        self.fleet[name] = rel
        self.changed = True
