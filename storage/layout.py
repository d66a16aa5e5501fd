"""Where things are in a store (the same keys in both backends, relative to the root) and the one rule
that depends on what is stored: a run_id is one run (docs/storage.md)."""
from __future__ import annotations

from analytics.errors import StoreError

from .ids import encode_id

__all__ = ["check_move", "fleet_file", "fleet_folder", "is_private", "run_key"]


def run_key(launcher_id: str, shot_count: int, run_id: str) -> str:
    """A run's folder relative to the store's root: partitioned by launcher and shot count, each id
    encoded by ``storage.ids.encode_id``. Each version of the run is a folder ``v=<version>/`` below it."""
    return (f"runs/launcher_id={encode_id(launcher_id)}/shot_count={int(shot_count)}"
            f"/run_id={encode_id(run_id)}")


def fleet_folder(launcher_id: str) -> str:
    """A launcher's fleet results relative to the root; each write is a folder ``v=<version>/`` below."""
    return f"fleet/launcher_id={encode_id(launcher_id)}"


def is_private(name: str) -> bool:
    """Whether a fleet file name is a launcher's private file (not a view): it starts with ``_``."""
    return name.startswith("_")


def fleet_file(launcher_id: str, version: str, name: str) -> str:
    """The file of fleet dataset ``name`` (``<name>.parquet``) or private file (``<name>.bin``) of one
    write of a launcher's results."""
    return f"{fleet_folder(launcher_id)}/v={version}/{name}.{'bin' if is_private(name) else 'parquet'}"


def check_move(stored: str | None, run_id: str, launcher_id: str, allow_move: bool) -> None:
    """Refuse (``StoreError`` naming both launchers) to store ``run_id`` under ``launcher_id`` when it
    is ``stored`` under another launcher, unless ``allow_move``."""
    if stored is not None and stored != launcher_id and not allow_move:
        raise StoreError(f"run {run_id!r} is stored under launcher {stored!r}; refusing to store it under "
                         f"launcher {launcher_id!r} (a run_id is one run in the whole store; move it on purpose "
                         "with allow_move)")
