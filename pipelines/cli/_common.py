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


def require_writer(command: str) -> None:
    """End a command that writes the store or the catalog when the settings say this process holds
    reader credentials (``BORE_READ_ONLY``), before anything is opened."""
    if settings().read_only:
        fail(f"{command} writes the store and the catalog, and BORE_READ_ONLY is set (reader credentials): "
             "run it with the writer's credentials (the deployment's workers ingest the inbox)")


def open_store(location: Optional[Path], create: bool = True):
    """The store named by the option, else the settings' (``$BORE_STORE``). With ``create=False``
    (every command that only reads a store) a folder that is not a store is refused and nothing is
    created (:func:`require_store`)."""
    from pipelines.settings import open_store as _open

    if not create:
        require_store(location)
    return _open(location, settings())


def require_store(location: Optional[Path]) -> None:
    """End the command when the store folder named by ``location`` (or ``$BORE_STORE``) does not
    exist or is not a store (has neither ``runs/`` nor ``_schema/``): opening a folder store creates
    it, so a mistyped ``--store`` would otherwise answer from a new, empty store. An
    ``s3://`` store is not checked here (its prefix exists once a run is written)."""
    from pipelines.settings import store_location

    loc = store_location(location, settings())
    if loc.startswith("s3://"):
        return
    root = Path(loc).absolute()
    via = "--store" if location is not None else ("$BORE_STORE" if settings().store != "bore-store" else
                                                  "the default store (./bore-store; --store or $BORE_STORE name another)")
    if not root.exists():
        fail(f"store {root} does not exist ({via}); 'bore ingest RUN_DIR --store {root}' creates it")
    if not ((root / "runs").is_dir() or (root / "_schema").is_dir()):
        fail(f"store {root}: is not a store (no runs/ or _schema/ in it; {via})")


def open_catalog(store, create: bool = True):
    """The run catalog of ``store`` (a store, a folder, or None for the settings' store). With
    ``create=False`` a catalog in a store folder that does not exist is refused (as :func:`require_store`);
    a catalog at ``$BORE_CATALOG_URL`` is opened as it is."""
    from pipelines.settings import open_catalog as _open

    if not create and not settings().catalog_url and (store is None or isinstance(store, (str, Path))):
        require_store(store)
    return _open(store, settings())


def pick_launcher(store, launcher: Optional[str]) -> str:
    """``--launcher``, else the store's only launcher; a store with none or several is refused."""
    if launcher:
        return launcher
    from pipelines.service import all_launchers

    ids = all_launchers(store)
    if len(ids) == 1:
        return ids[0]
    if not ids:
        fail(f"store {store.root} has no runs: nothing to report on")
    fail(f"--launcher: the store has {len(ids)} launchers ({', '.join(ids[:10])}{', ...' if len(ids) > 10 else ''}); "
         "name one")


def check_paths_exist(paths, option: str = "RUN_DIR") -> None:
    """End the command, before anything is opened or created, when a named path does not exist."""
    missing = [p for p in paths if not Path(p).exists()]
    if missing:
        fail(f"{option}: {', '.join(str(Path(p).absolute()) for p in missing)} "
             f"do{'es' if len(missing) == 1 else ''} not exist")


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
    from ._output import Stages, print_batch_end, print_run

    require_writer(f"bore {'acquire' if front_end == 'acquire' else 'ingest'}")
    check_paths_exist(paths)
    stages = Stages("ingest")
    stages(f"loading the pipeline for {len(paths)} path(s)")
    from pipelines import service
    st = open_store(store)
    cfg = load_config(config)
    lim = load_limits(st, limits)
    debug = debug or settings().debug

    def progress(event, rep, i, n):
        if event == "start":
            stages(f"run {i}/{n}: validating, registering, gridding, storing")
        elif event == "done":
            print_run(rep, i, n, debug)
        elif event == "refresh":
            stages("refreshing trends, findings and alerts")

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
