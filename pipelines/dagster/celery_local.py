"""A Celery deployment on loopback, for the end-to-end tests and ``bore bench campaign``: Debian's
``redis-server`` (the broker and the result backend) and PostgreSQL (Dagster's instance and the run
catalog) started on 127.0.0.1 on free ports in a temporary folder, Celery workers started with the
command docker-compose.yml's ``worker`` service runs (:data:`WORKER_COMMAND`), and a Dagster instance
whose run launcher sends every run to them as one Celery task
(``pipelines.dagster.celery_runs.CeleryRunLauncher``, as deploy/dagster.yaml). Runs are launched
through that instance (:meth:`Cluster.launch`, as the daemon's run queue does) or by the daemon
itself (:meth:`Cluster.start_daemon`). Every process is the leader of its own process group
(``setsid``), so :meth:`Cluster.kill_worker` takes a worker's pool processes with it and nothing
outlives the ``with`` block."""
from __future__ import annotations

import glob
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator, Optional

import pipelines

CODE_MODULE = "pipelines.dagster.celery_definitions"
#: what docker-compose.yml's ``worker`` service runs (tests/test_distributed.py checks they agree)
WORKER_COMMAND = ["dagster-celery", "worker", "start", "-A", "pipelines.dagster.celery_app", "-l", "WARNING"]
ROOT = Path(pipelines.__file__).resolve().parents[1]
BIN = Path(sys.executable).parent


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _debian_bin(name: str) -> Optional[str]:
    found = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))
    return found[-1] if found else shutil.which(name)


def _run_as_postgres() -> list[str]:
    """PostgreSQL refuses to run as root: run its binaries as the ``postgres`` user then."""
    return ["runuser", "-u", "postgres", "--"] if os.geteuid() == 0 else []


def unavailable() -> Optional[str]:
    """Why a loopback cluster cannot be started here (None: it can)."""
    if not shutil.which("redis-server"):
        return "no redis-server (Debian package redis-server)"
    if not _debian_bin("initdb") or not _debian_bin("pg_ctl"):
        return "no PostgreSQL binaries (Debian package postgresql)"
    if os.geteuid() == 0:
        import pwd

        try:
            pwd.getpwnam("postgres")
        except KeyError:
            return "running as root and there is no 'postgres' user to run PostgreSQL as"
    try:
        import dagster_celery  # noqa: F401
        import psycopg2  # noqa: F401  (dagster-postgres)
        import redis  # noqa: F401
    except ImportError as exc:
        return f"{exc.name} is not installed (pip install '.[distributed,test]')"
    return None


class Process:
    """A child process leading its own process group."""

    def __init__(self, name: str, args: list[str], env: dict, cwd: Path, log: Path):
        self.name, self.log = name, log
        self._fh = open(log, "ab")
        self.popen = subprocess.Popen(args, env=env, cwd=cwd, stdout=self._fh, stderr=subprocess.STDOUT,
                                      stdin=subprocess.DEVNULL, start_new_session=True)
        self.pgid = self.popen.pid

    def alive(self) -> bool:
        try:
            os.killpg(self.pgid, 0)
            return True
        except ProcessLookupError:
            return False

    def kill(self, sig: int = signal.SIGKILL) -> None:
        try:
            os.killpg(self.pgid, sig)
        except ProcessLookupError:
            pass

    def stop(self, grace_s: float = 10.0) -> None:
        """SIGTERM to the group, then SIGKILL to whatever is left of it."""
        self.kill(signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        while self.alive() and time.monotonic() < deadline:
            self.popen.poll()
            time.sleep(0.1)
        self.kill(signal.SIGKILL)
        try:
            self.popen.wait(timeout=10)
        except subprocess.TimeoutExpired:
            pass
        self._fh.close()

    def tail(self, n_chars: int = 3000) -> str:
        return self.log.read_text(errors="replace")[-n_chars:] if self.log.exists() else ""


def new_secret() -> str:
    """A password as ``bore deploy init`` makes them (``pipelines.deploy.new_secret``)."""
    from pipelines.deploy import new_secret as _new

    return _new()


@contextmanager
def local_redis(root: Path) -> Iterator[str]:
    """``redis://:PASSWORD@127.0.0.1:PORT`` of a redis-server without persistence in ``root``, which
    requires that fresh password (given in its config file, mode 0600, not on its command line)."""
    port, password = free_port(), new_secret()
    conf = root / "redis.conf"
    fd = os.open(conf, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    with os.fdopen(fd, "w") as fh:
        fh.write(f"requirepass {password}\n")
    proc = Process("redis", ["redis-server", str(conf), "--port", str(port), "--bind", "127.0.0.1", "--dir", str(root),
                             "--save", "", "--appendonly", "no", "--daemonize", "no"], dict(os.environ), root,
                   root / "redis.log")
    try:
        deadline = time.monotonic() + 30
        while True:
            try:
                with socket.create_connection(("127.0.0.1", port), timeout=1) as s:
                    s.sendall(f"AUTH {password}\r\nPING\r\n".encode())
                    if s.recv(32).startswith(b"+OK\r\n+PONG"):
                        break
            except OSError:
                pass
            if time.monotonic() > deadline or not proc.alive():
                raise RuntimeError(f"redis-server did not start: {proc.tail()}")
            time.sleep(0.1)
        yield f"redis://:{password}@127.0.0.1:{port}"
    finally:
        proc.stop()


@contextmanager
def local_postgres(superuser: str = "bore", max_connections: int = 200) -> Iterator[str]:
    """The SQLAlchemy URL of a PostgreSQL server on 127.0.0.1, its superuser ``superuser`` with a fresh
    password (SCRAM over TCP; the Unix socket, in a folder only ``postgres`` may enter, trusts), its
    data in a temporary folder of its own (owned by ``postgres`` when run as root), removed after.
    :func:`socket_dir` of the URL is where ``psql -h`` reaches it without a password."""
    prefix, port, password = _run_as_postgres(), free_port(), new_secret()
    root = Path(tempfile.mkdtemp(prefix="bore-pg-"))
    data, pg_ctl = root / "data", _debian_bin("pg_ctl")
    run = lambda args: subprocess.run(prefix + args, capture_output=True, text=True, timeout=120)  # noqa: E731
    started = False
    try:
        pwfile = root / "pwfile"
        pwfile.write_text(password + "\n")
        os.chmod(pwfile, 0o600)
        if prefix:
            shutil.chown(root, "postgres")
            shutil.chown(pwfile, "postgres")
        r = run([_debian_bin("initdb"), "-D", str(data), "--auth-local=trust", "--auth-host=scram-sha-256",
                 f"--pwfile={pwfile}", "-U", superuser, "-E", "UTF8", "--no-sync"])
        pwfile.unlink()
        if r.returncode:
            raise RuntimeError(f"initdb failed: {r.stderr.strip()[-500:]}")
        r = run([pg_ctl, "-D", str(data), "-l", str(root / "log"), "-w", "-t", "60", "-o",
                 f"-h 127.0.0.1 -p {port} -k {root} -c fsync=off -c max_connections={max_connections}", "start"])
        if r.returncode:
            raise RuntimeError(f"pg_ctl start failed: {(r.stderr or r.stdout).strip()[-500:]}")
        started = True
        _SOCKETS[port] = str(root)
        yield f"postgresql+psycopg://{superuser}:{password}@127.0.0.1:{port}/postgres"
    finally:
        _SOCKETS.pop(port, None)
        if started and run([pg_ctl, "-D", str(data), "-m", "fast", "-w", "-t", "30", "stop"]).returncode:
            run([pg_ctl, "-D", str(data), "-m", "immediate", "-w", "stop"])
        shutil.rmtree(root, ignore_errors=True)


_SOCKETS: dict[int, str] = {}


def socket_dir(url: str) -> Optional[str]:
    """The Unix-socket folder of a server :func:`local_postgres` started (None for any other)."""
    from sqlalchemy.engine import make_url

    return _SOCKETS.get(make_url(url).port)


def create_database(server_url: str, name: str) -> str:
    """A new empty database ``name`` on the server; its URL."""
    from sqlalchemy import create_engine, text
    from sqlalchemy.engine import make_url

    eng = create_engine(server_url, isolation_level="AUTOCOMMIT")
    with eng.connect() as c:
        c.execute(text(f'DROP DATABASE IF EXISTS "{name}"'))
        c.execute(text(f'CREATE DATABASE "{name}"'))
    eng.dispose()
    return make_url(server_url).set(database=name).render_as_string(hide_password=False)


def instance_yaml(dagster_pg_url: str, broker: str, max_concurrent_runs: Optional[int] = None) -> str:
    """The Dagster instance of the cluster: PostgreSQL storage, the Celery run launcher on ``broker``
    (``/0`` the broker, ``/1`` the result backend), pool ``bore_store`` limited to one step; with
    ``max_concurrent_runs``, the run queue of deploy/dagster.yaml (``QueuedRunCoordinator``, that many
    runs at once, looked at every 2 s), which the daemon drains."""
    queue = ("" if max_concurrent_runs is None else
             "run_coordinator:\n  module: dagster._core.run_coordinator\n  class: QueuedRunCoordinator\n"
             "  config:\n    dequeue_interval_seconds: 2\n")
    runs = "" if max_concurrent_runs is None else f"  runs:\n    max_concurrent_runs: {int(max_concurrent_runs)}\n"
    launcher = ("run_launcher:\n  module: pipelines.dagster.celery_runs\n  class: CeleryRunLauncher\n"
                f"  config:\n    broker: {broker}/0\n    backend: {broker}/1\n")
    return (f"storage:\n  postgres:\n    postgres_url: {dagster_pg_url}\n" + launcher +
            "concurrency:\n  pools:\n    default_limit: 1\n" + runs + queue +
            "run_monitoring:\n  enabled: false\ntelemetry:\n  enabled: false\n")


def set_store_pool_limit(cluster: "Cluster", limit: int = 1) -> None:
    """``dagster instance concurrency set bore_store 1`` before the first run. Left to the instance's
    ``default_limit``, runs that start together each create the pool's row on first use, and on
    PostgreSQL all but one fail (dagster 1.13.27: unique violation in
    ``initialize_concurrency_limit_to_default``); docker-compose.yml's ``pools`` service does the same."""
    from .run_assets import stored_run

    r = subprocess.run([str(BIN / "dagster"), "instance", "concurrency", "set", stored_run.op.pool, str(limit)],
                       env=cluster.env, cwd=cluster.root, capture_output=True, text=True, timeout=120)
    if r.returncode:
        raise RuntimeError(f"could not set the pool limit: {r.stderr.strip()[-500:]}")


@dataclass
class Cluster:
    root: Path
    env: dict
    broker: str
    workers: dict = field(default_factory=dict)
    daemon: Optional[Process] = None
    _instance: object = None
    _jobs: dict = field(default_factory=dict)

    @property
    def home(self) -> Path:
        return Path(self.env["DAGSTER_HOME"])

    def hostname(self, name: str) -> str:
        return f"{name}@{socket.gethostname()}"

    def start_worker(self, name: str, concurrency: int = 1) -> Process:
        cmd = [str(BIN / WORKER_COMMAND[0]), *WORKER_COMMAND[1:], "-n", name, "--", "--concurrency", str(concurrency),
               "--without-gossip", "--without-mingle"]
        self.workers[name] = p = Process(name, cmd, self.env, self.root, self.root / f"{name}.log")
        return p

    def wait_for_workers(self, names: list[str], timeout_s: float = 120.0) -> None:
        """Until every named worker answers a ping through the broker."""
        from celery import Celery

        app = Celery(broker=self.broker + "/0")
        want = {self.hostname(n) for n in names}
        deadline = time.monotonic() + timeout_s
        try:
            while True:
                answered = set((app.control.inspect(timeout=1.0).ping() or {}))
                if want <= answered:
                    return
                dead = [n for n in names if not self.workers[n].alive()]
                if dead or time.monotonic() > deadline:
                    raise RuntimeError(f"workers {sorted(want - answered)} did not come up: "
                                       + " | ".join(self.workers[n].tail(1500) for n in names))
                time.sleep(0.5)
        finally:
            app.close()

    def start_daemon(self, module: str = CODE_MODULE) -> Process:
        """``dagster-daemon run -m module`` (docker-compose.yml's ``daemon``, with the code location
        loaded by the daemon itself): the sensors, the schedule and the run queue, whose runs the
        instance's run launcher sends to the workers."""
        self.daemon = p = Process("daemon", [str(BIN / "dagster-daemon"), "run", "-m", module], self.env, self.root,
                                  self.root / "daemon.log")
        return p

    def kill_worker(self, name: str) -> None:
        """``kill -9`` the worker's whole process group (its main process and its pool processes)."""
        w = self.workers[name]
        w.kill(signal.SIGKILL)
        w.popen.wait(timeout=30)

    def launch(self, job: str, partition: Optional[str] = None, run_config: Optional[dict] = None,
               tags: Optional[dict] = None) -> str:
        """One Dagster run of ``job`` created in this process and launched through the instance (its
        run launcher sends it to the workers, as the daemon's run queue does); its run id."""
        from dagster._core.definitions.reconstruct import ReconstructableRepository

        if job not in self._jobs:
            recon = ReconstructableRepository.for_module(CODE_MODULE, "defs", working_directory=str(ROOT))
            recon_job = recon.get_reconstructable_job(job)
            self._jobs[job] = (recon_job.get_definition(), recon_job.get_python_origin())
        job_def, origin = self._jobs[job]
        run = self._launcher().create_run_for_job(
            job_def=job_def, run_config=run_config or {}, job_code_origin=origin,
            tags={**({"dagster/partition": partition} if partition else {}), **(tags or {})})
        self._instance.launch_run(run.run_id, workspace=None)
        return run.run_id

    def _launcher(self):
        """This process's instance of the cluster (its run launcher sends the runs), opened once."""
        if self._instance is None:
            self._instance = self.instance()
        return self._instance

    def finished(self, run_id: str) -> bool:
        return self._launcher().get_run_by_id(run_id).is_finished

    def wait(self, run_ids: list[str], timeout_s: float = 600.0) -> None:
        """Until the runs ended; RuntimeError with the errors of any that did not succeed."""
        import dagster as dg

        deadline = time.monotonic() + timeout_s
        for rid in run_ids:
            while not self.finished(rid):
                if time.monotonic() > deadline:
                    raise RuntimeError(f"run {rid} did not finish in {timeout_s:.0f} s: "
                                       + " | ".join(w.tail(1500) for w in self.workers.values()))
                time.sleep(0.1)
            run = self._instance.get_run_by_id(rid)
            if run.status != dg.DagsterRunStatus.SUCCESS:
                errors = [e.message for e in self._instance.all_logs(rid)
                          if e.dagster_event is not None and e.dagster_event.is_failure]
                raise RuntimeError(f"run {rid} ({run.job_name}) ended {run.status.value}: {errors[-3:]}")

    def instance(self):
        import dagster as dg

        return dg.DagsterInstance.from_config(str(self.home))


@contextmanager
def local_cluster(root: Path, *, store: str, inbox: str, pg_server_url: Optional[str] = None,
                  visibility_timeout_s: float = 900.0, extra_env: Optional[dict] = None,
                  max_concurrent_runs: Optional[int] = None) -> Iterator[Cluster]:
    """Redis, PostgreSQL (``pg_server_url``, else one started here), a Dagster home and the
    environment every worker and run shares; no worker yet (:meth:`Cluster.start_worker`), no daemon
    (:meth:`Cluster.start_daemon`; ``max_concurrent_runs``: the run queue it drains)."""
    root = Path(root)
    root.mkdir(parents=True, exist_ok=True)
    with ExitStack() as stack:
        broker = stack.enter_context(local_redis(root))
        if pg_server_url is None:
            pg_server_url = stack.enter_context(local_postgres())
        tag = f"{os.getpid()}_{time.time_ns() % 10**9}"
        catalog_url = create_database(pg_server_url, f"bore_catalog_{tag}")
        dagster_url = create_database(pg_server_url, f"dagster_{tag}").replace("+psycopg", "+psycopg2")
        home = root / "dagster_home"
        home.mkdir(exist_ok=True)
        (home / "dagster.yaml").write_text(instance_yaml(dagster_url, broker, max_concurrent_runs))
        env = {**os.environ,
               "PATH": os.pathsep.join([str(BIN), os.environ.get("PATH", "")]),
               "PYTHONPATH": os.pathsep.join(p for p in (str(ROOT), os.environ.get("PYTHONPATH")) if p),
               "DAGSTER_HOME": str(home), "BORE_STORE": store, "BORE_INBOX": inbox, "BORE_CATALOG_URL": catalog_url,
               "BORE_CELERY_BROKER": f"{broker}/0", "BORE_CELERY_BACKEND": f"{broker}/1",
               "BORE_CELERY_VISIBILITY_TIMEOUT_S": str(visibility_timeout_s),
               **(extra_env or {})}
        cluster = Cluster(root=root, env=env, broker=broker)
        set_store_pool_limit(cluster)
        try:
            yield cluster
        finally:
            if cluster._instance is not None:
                cluster._instance.dispose()
            procs = list(cluster.workers.values()) + ([cluster.daemon] if cluster.daemon else [])
            for p in procs:
                p.kill(signal.SIGKILL)
            for p in procs:
                p.stop(grace_s=0)
