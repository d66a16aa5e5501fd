"""What the commands open from their options and ``pipelines.settings``: the store, the run
catalog, the maintenance limits, the stage settings; and parsing of list options.

Each helper imports its library when called, so ``bore --help`` does not pay for it."""
from __future__ import annotations

from pathlib import Path
from typing import Optional

from ._output import fail

STORE_HELP = "Store folder or s3://bucket/prefix (default: $BORE_STORE, else ./bore-store)."
LIMITS_HELP = ("Maintenance limits file (TOML) for the alerts (default: $BORE_LIMITS, else STORE/limits.toml, "
               "else the packaged example limits).")


def settings():
    from pipelines.settings import get_settings

    return get_settings()


def open_store(location: Optional[Path]):
    """The store named by the option, else the settings' (``$BORE_STORE``)."""
    from pipelines.settings import open_store as _open

    return _open(location, settings())


def open_catalog(store):
    """The run catalog of ``store`` (a store, a folder, or None for the settings' store)."""
    from pipelines.settings import open_catalog as _open

    return _open(store, settings())


def load_limits(store, path: Optional[Path]):
    """The maintenance limits: ``--limits``, else ``$BORE_LIMITS``, else STORE/limits.toml, else the example."""
    from pipelines.service import load_limits as _load

    return _load(store.root, path)


def load_config(path: Optional[Path]):
    """The stage settings of ``--config``, else ``$BORE_CONFIG``, else the defaults."""
    from pipelines.config import load_pipeline_config

    return load_pipeline_config(path or settings().config_path)


def ingest_batch(paths: list[Path], store: Optional[Path], config: Optional[Path], limits: Optional[Path],
                 front_end: str, refresh: bool = True, debug: bool = False, allow_move: bool = False):
    """``service.ingest_runs`` of ``paths`` into the store of the options, printing each run as it is
    done, then the launchers refreshed and the totals; returns the BatchReport (the caller exits
    with its ``exit_code``)."""
    from pipelines import service

    from ._output import print_batch_end, print_run

    st = open_store(store)
    cfg = load_config(config)
    lim = load_limits(st, limits)
    debug = debug or settings().debug

    def progress(event, rep, i, n):
        if event == "done":
            print_run(rep, i, n, debug)

    report = service.ingest_runs(paths, st, open_catalog(st), cfg, lim, progress=progress, front_end=front_end,
                                 refresh=refresh, allow_move=allow_move)
    print_batch_end(report, st.root)
    return report


def ints(text: str, option: str) -> list[int]:
    """Comma-separated non-negative whole numbers, e.g. ``0,300,600``."""
    try:
        values = [int(v) for v in text.split(",") if v.strip()]
    except ValueError:
        fail(f"{option}: expected comma-separated whole numbers such as 0,300,600, got {text!r}")
    if not values or min(values) < 0:
        fail(f"{option}: expected non-negative whole numbers, got {text!r}")
    return values


def floats(text: str, option: str, count: int | None = None) -> list[float]:
    """Comma-separated numbers (exactly ``count`` of them when given)."""
    try:
        values = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        values = []
    if not values or (count is not None and len(values) != count):
        fail(f"{option}: expected {count or 'one or more'} comma-separated numbers, got {text!r}")
    return values
