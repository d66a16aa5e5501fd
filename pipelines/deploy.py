"""The compose deployment's secrets: ``bore deploy init`` (or ``make deploy-init``, or
``python3 -m pipelines.deploy init`` where the project is not installed: this module needs only the
standard library) writes them, ``bore deploy rotate NAME`` replaces one.

What ``init`` writes next to ``docker-compose.yml`` (``--dir``, default the current folder):

* ``.env`` (mode 0600): every password and key ``docker-compose.yml`` reads, each a fresh
  ``secrets.token_urlsafe(32)`` (256 random bits; letters, digits, ``-`` and ``_``: safe inside URLs,
  YAML and shell), and the user names. An existing ``.env`` is never overwritten: its values are
  kept, only the variables it lacks are added (a newer version of the deployment may read more).
* ``deploy/secrets/`` (mode 0700): ``htpasswd`` for the proxy's basic auth (``BORE_UI_USER`` and a
  salted SHA-512-crypt hash of ``BORE_UI_PASSWORD``), and ``tls.crt`` / ``tls.key``, the proxy's TLS
  certificate: the one given (``--cert`` / ``--key``), else a self-signed one made with ``openssl``
  for ``localhost``, ``127.0.0.1`` and ``--hostname``. Existing files are kept.

Nothing here prints a secret. ``docs/security.md`` says who holds which, and how to rotate each.
"""
from __future__ import annotations

import argparse
import fcntl
import hashlib
import os
import re
import secrets
import shutil
import subprocess
import sys
import tempfile
from contextlib import contextmanager
from pathlib import Path
from typing import Optional

#: the secrets of .env: variable -> what it is (the comment written above it)
SECRETS = {
    "BORE_PG_ADMIN_PASSWORD": "PostgreSQL superuser 'postgres' (held by the postgres service only)",
    "BORE_PG_PASSWORD": "PostgreSQL role 'bore': writes Dagster's database and the run catalog",
    "BORE_PG_READER_PASSWORD": "PostgreSQL role 'bore_reader': SELECT only on the run catalog (the planner)",
    "BORE_MINIO_ROOT_PASSWORD": "MinIO root (held by minio and the one-shot minio-init only)",
    "BORE_S3_WRITER_SECRET": "MinIO user BORE_S3_WRITER_KEY_ID: reads and writes the store and Dagster's bucket",
    "BORE_S3_READER_SECRET": "MinIO user BORE_S3_READER_KEY_ID: reads the store bucket only (the planner)",
    "BORE_REDIS_PASSWORD": "Redis (the Celery broker and result backend)",
    "BORE_UI_PASSWORD": "the Dagster UI's basic auth through the proxy, user BORE_UI_USER",
}
#: names that are not secret but live beside them (the compose file reads them from .env too)
NAMES = {
    "BORE_MINIO_ROOT_USER": "bore-admin",
    "BORE_S3_WRITER_KEY_ID": "bore-writer",
    "BORE_S3_READER_KEY_ID": "bore-reader",
    "BORE_UI_USER": "bore",
}
INIT_COMMAND = "make deploy-init"  # what docker-compose.yml's ${VAR:?...} messages name
SECRETS_DIR = Path("deploy") / "secrets"
HTPASSWD, CERT, KEY = "htpasswd", "tls.crt", "tls.key"
_LINE = re.compile(r"^\s*([A-Za-z_][A-Za-z0-9_]*)\s*=(.*)$")


class DeployError(Exception):
    """A one-line reason the command did not do its work (nothing half-written)."""


def new_secret() -> str:
    return secrets.token_urlsafe(32)


# ---------------------------------------------------------------------------------------- .env
def read_env(path: Path) -> dict[str, str]:
    """``KEY=value`` lines of a .env (comments and blank lines skipped; surrounding quotes removed)."""
    out = {}
    for n, line in enumerate(path.read_text().splitlines(), 1):
        if not line.strip() or line.lstrip().startswith("#"):
            continue
        m = _LINE.match(line)
        if not m:
            raise DeployError(f"{path}: line {n}: expected KEY=value, got {line.strip()[:40]!r}")
        value = m.group(2).strip()
        if len(value) >= 2 and value[0] == value[-1] and value[0] in "'\"":
            value = value[1:-1]
        out[m.group(1)] = value
    return out


def _atomic_write(path: Path, text: str, mode: int, exclusive: bool = False) -> None:
    """``text`` to ``path`` by temp + rename, with ``mode`` from the first byte on; ``exclusive``:
    only if ``path`` does not exist (a hard link, which fails on an existing name)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        os.fchmod(fd, mode)
        with os.fdopen(fd, "w") as fh:
            fh.write(text)
            fh.flush()
            os.fsync(fh.fileno())
        if exclusive:
            try:
                os.link(tmp, path)
            except FileExistsError:
                raise DeployError(f"{path} appeared while it was being written (another 'deploy init'?): "
                                  "kept it, run again") from None
        else:
            os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


@contextmanager
def _locked(root: Path):
    """One ``init`` or ``rotate`` at a time in ``root`` (flock on the folder itself)."""
    fd = os.open(root, os.O_RDONLY)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _env_block(values: dict[str, str]) -> str:
    lines = []
    for key, value in values.items():
        what = SECRETS.get(key)
        if what:
            lines.append(f"# {what}")
        lines.append(f"{key}={value}")
    return "\n".join(lines) + "\n"


ENV_HEADER = ("# The bore deployment's secrets, written by 'bore deploy init' (make deploy-init). Never commit\n"
              "# this file (.gitignore keeps it out). 'bore deploy rotate NAME' replaces one; docs/security.md.\n")


def write_env(root: Path) -> tuple[Path, list[str]]:
    """``root/.env`` with every variable of :data:`NAMES` and :data:`SECRETS`: created (0600) when
    missing, else only the missing variables are appended (existing values kept). Returns the
    path and the variables written."""
    path = root / ".env"
    wanted = {**NAMES, **{k: "" for k in SECRETS}}
    if path.exists():
        have = read_env(path)
        missing = {k: (v or new_secret()) for k, v in wanted.items() if k not in have}
        if missing:
            text = path.read_text()
            _atomic_write(path, text + ("" if text.endswith("\n") or not text else "\n") + _env_block(missing),
                          0o600)
        elif path.stat().st_mode & 0o077:
            os.chmod(path, 0o600)
        return path, list(missing)
    values = {k: (v or new_secret()) for k, v in wanted.items()}
    _atomic_write(path, ENV_HEADER + _env_block(values), 0o600, exclusive=True)
    return path, list(values)


def set_env_value(path: Path, key: str, value: str) -> None:
    """Replace ``key``'s value in the .env at ``path`` (atomic, mode 0600), other lines untouched."""
    lines, done = [], False
    for line in path.read_text().splitlines():
        m = _LINE.match(line)
        if m and m.group(1) == key:
            line, done = f"{key}={value}", True
        lines.append(line)
    if not done:
        lines.append(f"{key}={value}")
    _atomic_write(path, "\n".join(lines) + "\n", 0o600)


# ------------------------------------------------------------------------------- SHA-512-crypt
_B64 = "./0123456789ABCDEFGHIJKLMNOPQRSTUVWXYZabcdefghijklmnopqrstuvwxyz"


def _repeat(digest: bytes, n: int) -> bytes:
    return digest * (n // len(digest)) + digest[:n % len(digest)]


def sha512_crypt(password: str, salt: Optional[str] = None, rounds: int = 5000) -> str:
    """``$6$salt$hash``: SHA-512-crypt (U. Drepper's specification, glibc's ``crypt()`` with a ``$6$``
    salt), which nginx's ``auth_basic_user_file`` checks through the C library's ``crypt``. Written
    out here because Python's ``crypt`` module is deprecated (gone in 3.13)."""
    if salt is None:
        salt = "".join(secrets.choice(_B64) for _ in range(16))
    s, p = salt[:16].encode(), password.encode()
    b = hashlib.sha512(p + s + p).digest()
    a = hashlib.sha512(p + s + _repeat(b, len(p)))
    n = len(p)
    while n:
        a.update(b if n & 1 else p)
        n >>= 1
    c = a.digest()
    pp = _repeat(hashlib.sha512(p * len(p)).digest(), len(p))
    ss = _repeat(hashlib.sha512(s * (16 + c[0])).digest(), len(s))
    for i in range(rounds):
        h = hashlib.sha512(pp if i & 1 else c)
        if i % 3:
            h.update(ss)
        if i % 7:
            h.update(pp)
        h.update(c if i & 1 else pp)
        c = h.digest()
    out = []
    for k in range(21):
        trio = (k, k + 21, k + 42)
        b2, b1, b0 = trio[k % 3:] + trio[:k % 3]
        w = (c[b2] << 16) | (c[b1] << 8) | c[b0]
        out += [_B64[(w >> (6 * j)) & 63] for j in range(4)]
    out += [_B64[(c[63] >> (6 * j)) & 63] for j in range(2)]
    prefix = "$6$" if rounds == 5000 else f"$6$rounds={rounds}$"
    return f"{prefix}{salt[:16]}${''.join(out)}"


def write_htpasswd(secrets_dir: Path, user: str, password: str) -> Path:
    """``user:$6$...`` (0644: nginx's worker, another user in its container, reads it at each request;
    the folder is 0700, so no other user of the host can)."""
    if not re.fullmatch(r"[A-Za-z0-9._-]+", user):
        raise DeployError(f"BORE_UI_USER: expected letters, digits, '.', '_' or '-', got {user!r}")
    path = secrets_dir / HTPASSWD
    _atomic_write(path, f"{user}:{sha512_crypt(password)}\n", 0o644)
    return path


# -------------------------------------------------------------------------------- certificate
def self_signed_certificate(secrets_dir: Path, hostname: Optional[str], days: int = 825) -> tuple[Path, Path]:
    """A self-signed ECDSA P-256 certificate for ``localhost``, ``127.0.0.1`` and ``hostname``, made
    with ``openssl`` (key 0600)."""
    openssl = shutil.which("openssl")
    if not openssl:
        raise DeployError("openssl is not installed (apt-get install openssl), or give --cert and --key")
    names = ["DNS:localhost", "IP:127.0.0.1"] + ([f"DNS:{hostname}"] if hostname else [])
    cn = hostname or "localhost"
    with tempfile.TemporaryDirectory(dir=secrets_dir) as tmp:
        crt, key = Path(tmp) / CERT, Path(tmp) / KEY
        r = subprocess.run([openssl, "req", "-x509", "-newkey", "ec", "-pkeyopt", "ec_paramgen_curve:prime256v1",
                            "-nodes", "-sha256", "-days", str(days), "-keyout", str(key), "-out", str(crt),
                            "-subj", f"/CN={cn}", "-addext", f"subjectAltName={','.join(names)}"],
                           capture_output=True, text=True, timeout=60)
        if r.returncode:
            raise DeployError(f"openssl could not make the certificate: {r.stderr.strip().splitlines()[-1:]}")
        os.chmod(key, 0o600)
        os.chmod(crt, 0o644)
        os.replace(key, secrets_dir / KEY)
        os.replace(crt, secrets_dir / CERT)
    return secrets_dir / CERT, secrets_dir / KEY


def install_certificate(secrets_dir: Path, cert: Path, key: Path) -> tuple[Path, Path]:
    """The operator's certificate and key, copied in (key 0600)."""
    for p, what in ((cert, "--cert"), (key, "--key")):
        if not p.is_file():
            raise DeployError(f"{what}: {p} does not exist")
    if "BEGIN" not in cert.read_text(errors="replace") or "PRIVATE KEY" not in key.read_text(errors="replace"):
        raise DeployError(f"--cert/--key: expected PEM files (a certificate, a private key), got {cert}, {key}")
    _atomic_write(secrets_dir / CERT, cert.read_text(), 0o644)
    _atomic_write(secrets_dir / KEY, key.read_text(), 0o600)
    return secrets_dir / CERT, secrets_dir / KEY


# -------------------------------------------------------------------------------- commands
def init(root: Path, hostname: Optional[str] = None, cert: Optional[Path] = None,
         key: Optional[Path] = None) -> list[str]:
    """Write what is missing of .env and deploy/secrets/ (see the module docstring); returns one
    line per thing done or kept."""
    root = Path(root)
    if not root.is_dir():
        raise DeployError(f"--dir: {root} is not a folder")
    if (cert is None) != (key is None):
        raise DeployError("--cert and --key: give both or neither")
    with _locked(root):
        return _init(root, hostname, cert, key)


def _init(root: Path, hostname: Optional[str], cert: Optional[Path], key: Optional[Path]) -> list[str]:
    env_path, added = write_env(root)
    said = [f"{env_path}: {'wrote ' + str(len(added)) + ' variables' if added else 'kept (has every variable)'}"
            + (" (mode 0600)" if added else "")]
    env = read_env(env_path)
    sdir = root / SECRETS_DIR
    sdir.mkdir(parents=True, exist_ok=True)
    os.chmod(sdir, 0o700)
    ht = sdir / HTPASSWD
    if ht.exists() and "BORE_UI_PASSWORD" not in added:
        said.append(f"{ht}: kept")
    else:
        write_htpasswd(sdir, env["BORE_UI_USER"], env["BORE_UI_PASSWORD"])
        said.append(f"{ht}: wrote (user {env['BORE_UI_USER']}, password BORE_UI_PASSWORD in .env)")
    if cert is not None:
        install_certificate(sdir, Path(cert), Path(key))
        said.append(f"{sdir / CERT}: installed from {cert}")
    elif (sdir / CERT).exists() and (sdir / KEY).exists():
        said.append(f"{sdir / CERT}: kept")
    else:
        self_signed_certificate(sdir, hostname)
        said.append(f"{sdir / CERT}: wrote a self-signed certificate for localhost, 127.0.0.1"
                    + (f", {hostname}" if hostname else "") + " (browsers will warn: give --cert/--key for a real one)")
    return said


#: what to do after ``rotate`` changed each secret in .env (docs/security.md says the same)
ROTATE_STEPS = {
    "BORE_PG_ADMIN_PASSWORD": "docker compose exec postgres psql -U postgres -c \"ALTER ROLE postgres PASSWORD "
                              "'<the new BORE_PG_ADMIN_PASSWORD>'\"",
    "BORE_PG_PASSWORD": "docker compose exec postgres psql -U postgres -c \"ALTER ROLE bore PASSWORD "
                        "'<the new BORE_PG_PASSWORD>'\" && docker compose up -d",
    "BORE_PG_READER_PASSWORD": "docker compose up -d   (the one-shot 'catalog' service sets it)",
    "BORE_MINIO_ROOT_PASSWORD": "docker compose up -d   (minio starts with the new root password)",
    "BORE_S3_WRITER_SECRET": "docker compose up -d   (the one-shot 'minio-init' service sets it)",
    "BORE_S3_READER_SECRET": "docker compose up -d   (the one-shot 'minio-init' service sets it)",
    "BORE_REDIS_PASSWORD": "docker compose up -d   (redis and every client restart with it; queued steps are kept)",
    "BORE_UI_PASSWORD": "docker compose restart proxy   (deploy/secrets/htpasswd was rewritten)",
}


def rotate(root: Path, name: str) -> list[str]:
    """A new random value for the secret ``name`` in ``root/.env`` (and the htpasswd for the UI's);
    returns the lines to print: what changed and the command that makes the deployment use it."""
    env_path = Path(root) / ".env"
    if name not in SECRETS:
        raise DeployError(f"NAME: expected one of {', '.join(SECRETS)}, got {name!r}")
    if not env_path.exists():
        raise DeployError(f"{env_path} does not exist: '{INIT_COMMAND}' (or 'bore deploy init') writes it")
    with _locked(Path(root)):
        return _rotate(Path(root), env_path, name)


def _rotate(root: Path, env_path: Path, name: str) -> list[str]:
    read_env(env_path)  # refuses a malformed file before anything is written
    value = new_secret()
    if name == "BORE_UI_PASSWORD":
        sdir = Path(root) / SECRETS_DIR
        sdir.mkdir(parents=True, exist_ok=True)
        write_htpasswd(sdir, read_env(env_path)["BORE_UI_USER"], value)
    set_env_value(env_path, name, value)
    return [f"{env_path}: {name} replaced", f"now: {ROTATE_STEPS[name]}"]


def main(argv: Optional[list[str]] = None) -> int:
    ap = argparse.ArgumentParser(prog="python3 -m pipelines.deploy", description=__doc__.split("\n\n")[0])
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("init", help="write .env and deploy/secrets/ (what is missing)")
    p.add_argument("--dir", type=Path, default=Path("."))
    p.add_argument("--hostname", default=None)
    p.add_argument("--cert", type=Path, default=None)
    p.add_argument("--key", type=Path, default=None)
    r = sub.add_parser("rotate", help="a new value for one secret of .env")
    r.add_argument("name")
    r.add_argument("--dir", type=Path, default=Path("."))
    args = ap.parse_args(argv)
    try:
        lines = (init(args.dir, args.hostname, args.cert, args.key) if args.command == "init"
                 else rotate(args.dir, args.name))
    except (DeployError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
