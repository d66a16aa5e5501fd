"""``make dagster``: the single-host Dagster deployment as three processes, without ``dagster dev``.

    python -m pipelines.dagster.local [-h HOST] [-p PORT]      (DAGSTER_HOME must be set)

It starts, in this order (:func:`commands`):

1. one code server, ``dagster api grpc -m pipelines.dagster.definitions`` on a Unix socket in a
   folder of its own that only this user may enter (mode 0700, under the temporary folder): no
   TCP port, so no other user of the host can ask it to launch a run;
2. once it accepts connections, the UI, ``dagster-webserver -w WORKSPACE -h HOST -p PORT``, and the
   daemon, ``dagster-daemon run -w WORKSPACE``, where ``WORKSPACE`` is
   ``$DAGSTER_HOME/local-workspace.yaml`` (:func:`workspace_yaml`, written at each start: the code
   server as a ``grpc_server`` location).

This is what ``dagster dev`` runs, less its code-server **proxy**: ``dagster dev`` puts a
``dagster code-server start`` process between the UI, the daemon and the code server, which
heartbeats its server every second and answers the UI's and the daemon's one-second watches itself.
Idle, that proxy was ~2.2 % of a core of ``dagster dev``'s 8.5 % (one sitting, 2026-12-25;
docs/deployment.md#make-dagster-warm-runs-and-idle-cost).

Its children die with it: each asks the kernel for SIGTERM when this process dies
(``PR_SET_PDEATHSIG``), so a ``kill -9`` of this process leaves no code server behind; SIGINT (Ctrl-C)
and SIGTERM stop all three, the code server last. When one of them exits by itself, the others are
stopped and this process exits non-zero, naming it. A second one over the same DAGSTER_HOME is
refused (a lock, ``$DAGSTER_HOME/local.lock``). After changing the project's code, restart it
(the UI's "Reload" asks the same code server again); for that edit loop ``dagster dev -m
pipelines.dagster.definitions`` works as before.
"""
from __future__ import annotations

import argparse
import ctypes
import fcntl
import json
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

CODE_MODULE = "pipelines.dagster.definitions"
#: the code location's name: ``dagster dev -m`` names it after the module, so a home that ``dagster dev``
#: used keeps its sensors' cursors and its runs' location
LOCATION = CODE_MODULE
WORKSPACE = "local-workspace.yaml"
LOCK = "local.lock"
BIN = Path(sys.executable).parent
_PR_SET_PDEATHSIG = 1


def workspace_yaml(sock: Path) -> str:
    """The workspace the UI and the daemon load: the code server on the Unix socket ``sock``."""
    return ("load_from:\n  - grpc_server:\n      host: localhost\n"
            f"      socket: {json.dumps(str(sock))}\n      location_name: {LOCATION}\n")


def commands(workspace: Path, sock: Path, host: str, port: int) -> dict[str, list[str]]:
    """The three processes, by name, in the order they start."""
    return {"code server": [str(BIN / "dagster"), "api", "grpc", "-m", CODE_MODULE, "--socket", str(sock)],
            "webserver": [str(BIN / "dagster-webserver"), "-w", str(workspace), "-h", host, "-p", str(port)],
            "daemon": [str(BIN / "dagster-daemon"), "run", "-w", str(workspace)]}


def _die_with_parent() -> None:  # in the child, between fork and exec
    try:
        ctypes.CDLL(None, use_errno=True).prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):  # not Linux: Ctrl-C still reaches the whole group
        pass


def _accepts(sock: Path) -> bool:
    try:
        with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
            s.settimeout(1)
            s.connect(str(sock))
            return True
    except OSError:
        return False


class _Stop(Exception):
    pass


def _stop_signal(signum, _frame):
    raise _Stop(signal.Signals(signum).name)


def _stop(procs: dict[str, subprocess.Popen], grace_s: float = 15.0) -> None:
    """SIGTERM to the UI and the daemon, then to the code server; SIGKILL to what is left after
    ``grace_s``."""
    for group in ([n for n in procs if n != "code server"], ["code server"]):
        for name in group:
            if name in procs and procs[name].poll() is None:
                procs[name].terminate()
        deadline = time.monotonic() + grace_s
        for name in group:
            if name not in procs:
                continue
            try:
                procs[name].wait(max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                procs[name].kill()
                procs[name].wait()


def serve(home: Path, host: str, port: int, ready_timeout_s: float = 300.0) -> int:
    """Start the three processes and wait; the exit status (0 when stopped by a signal)."""
    private = Path(tempfile.mkdtemp(prefix="bore-dagster-"))  # mode 0700; short, for a socket's path
    sock = private / "code.sock"
    workspace = home / WORKSPACE
    tmp = workspace.with_suffix(".tmp")
    tmp.write_text(workspace_yaml(sock))
    tmp.replace(workspace)
    cmds = commands(workspace, sock, host, port)
    procs: dict[str, subprocess.Popen] = {}
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, _stop_signal)
    try:
        procs["code server"] = subprocess.Popen(cmds["code server"], stdin=subprocess.DEVNULL,
                                                preexec_fn=_die_with_parent)
        deadline = time.monotonic() + ready_timeout_s
        while not _accepts(sock):
            if procs["code server"].poll() is not None:
                raise _Stop(f"the code server exited with status {procs['code server'].returncode} before "
                            "it was ready (its messages are above)")
            if time.monotonic() > deadline:
                raise _Stop(f"the code server did not answer on {sock} within {ready_timeout_s:.0f} s")
            time.sleep(0.2)
        for name in ("webserver", "daemon"):
            procs[name] = subprocess.Popen(cmds[name], stdin=subprocess.DEVNULL, preexec_fn=_die_with_parent)
        print(f"bore: Dagster UI on http://{host}:{port} (code server on {sock}, daemon); "
              "Ctrl-C stops all three", flush=True)
        while True:
            pid, status = os.wait()  # blocks: no polling while idle
            name = next((n for n, p in procs.items() if p.pid == pid), None)
            if name is not None:
                procs[name].returncode = os.waitstatus_to_exitcode(status)
                raise _Stop(f"the {name} exited with status {procs[name].returncode}")
    except _Stop as why:
        reason = str(why)
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        _stop(procs)
        if reason in ("SIGINT", "SIGTERM"):
            return 0
        print(f"bore: {reason}; stopped the others", file=sys.stderr, flush=True)
        return 1
    finally:
        workspace.unlink(missing_ok=True)
        shutil.rmtree(private, ignore_errors=True)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m pipelines.dagster.local", add_help=False,
                                 description="The Dagster UI, daemon and code server of `make dagster` "
                                             "(DAGSTER_HOME, BORE_STORE, BORE_INBOX from the environment).")
    ap.add_argument("--help", action="help", help="show this help and exit")
    ap.add_argument("-h", "--host", default="127.0.0.1", help="the UI's address (default 127.0.0.1)")
    ap.add_argument("-p", "--port", type=int, default=3000, help="the UI's port (default 3000)")
    args = ap.parse_args(argv)
    home = os.environ.get("DAGSTER_HOME")
    if not home or not Path(home).is_dir():
        print(f"bore: DAGSTER_HOME must name an existing folder (got {home!r})", file=sys.stderr)
        return 2
    home_dir = Path(home).absolute()
    with open(home_dir / LOCK, "a") as lock:  # one deployment per home: the workspace file is its own
        try:
            fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            print(f"bore: another `make dagster` (python -m pipelines.dagster.local) runs over {home_dir}; "
                  "stop it first, or give this one another DAGSTER_HOME", file=sys.stderr)
            return 2
        return serve(home_dir, args.host, args.port)


if __name__ == "__main__":
    sys.exit(main())
