"""The deployment lets no one in where they do not belong (issue 23), as far as a machine without a
container engine can check it: no secret in the compose files (every one a ``${VAR:?...}`` from the
``.env`` that ``bore deploy init`` writes), nothing published but the proxy (the databases, the
object store and the broker on 127.0.0.1 only, and only through docker-compose.expose.yml), every image
pinned, the init command's files (mode, never overwritten, the htpasswd hash), the proxy's own
configuration file run in Debian's nginx in front of a real dagster-webserver (401 without
credentials, 200 with them), and Redis refusing a client without its password."""
from __future__ import annotations

import http.client
import os
import re
import shutil
import ssl
import stat
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from base64 import b64encode
from pathlib import Path

import pytest
import yaml

from pipelines.deploy import NAMES, SECRETS, read_env, sha512_crypt

from . import compose

ROOT = compose.ROOT
RAW = compose.load()
EXPOSE = compose.load(compose.EXPOSE_FILE)
PROXY_PORT = 8443  # the port nginx listens on in its container (deploy/nginx/bore.conf)
SECRET_NAME = re.compile(r"PASSWORD|SECRET|KEY_ID|ACCESS_KEY|AUTH|TOKEN|MC_HOST", re.I)
REF = re.compile(r"\$\{([A-Z0-9_]+):\?([^}]*)\}")


def _strings(node, path=()):
    if isinstance(node, dict):
        for k, v in node.items():
            yield from _strings(v, path + (str(k),))
    elif isinstance(node, list):
        for i, v in enumerate(node):
            yield from _strings(v, path + (str(i),))
    elif isinstance(node, str):
        yield path, node


def literal_secrets(doc: dict) -> list[str]:
    """Where a compose document holds a credential that is not a ``${VAR:?...}`` reference: a variable
    whose name says secret with any text of its own, or a URL whose user-info password is literal."""
    bad = []
    for path, value in _strings(doc):
        where = ".".join(path)
        if path and path[-2:-1] == ("environment",) and SECRET_NAME.search(path[-1]):
            rest = REF.sub("", value)
            if re.sub(r"^https?://|[:@]|minio:9000$", "", rest):  # only refs, URL punctuation, the host
                bad.append(where)
        for m in re.finditer(r"://([^/@\s]*)@", value):
            userinfo = m.group(1)
            password = userinfo.split(":", 1)[1] if ":" in userinfo else ""
            if password and not REF.fullmatch(password):
                bad.append(where)
    return bad


def test_no_literal_secret_in_the_compose_files():
    assert literal_secrets(RAW) == [] and literal_secrets(EXPOSE) == []
    text = compose.COMPOSE_FILE.read_text()
    for old in ("bore-secret", "bore-minio-secret"):  # the passwords the file used to carry
        assert old not in text
    # every reference fails loudly without .env, naming the command that writes it; and names a
    # variable `bore deploy init` writes (so the stack starts once it has run)
    refs = REF.findall(text)
    assert refs and all("make deploy-init" in msg for _, msg in refs)
    ui = {"BORE_UI_USER", "BORE_UI_PASSWORD"}  # those go into deploy/secrets/htpasswd, not the compose file
    assert {name for name, _ in refs} == (set(SECRETS) | set(NAMES)) - ui
    assert not re.search(r"\$\{(?![A-Z0-9_]+(:\?|:-))", text), "a ${VAR} without :? (secret) or :- (default)"
    with pytest.raises(compose.Unset, match="make deploy-init"):
        compose.interpolate(text, {})
    # secrets never reach a command line (every user of the host sees those in ps)
    for name, svc in RAW["services"].items():
        for key in ("command", "entrypoint"):
            assert "${" not in str(svc.get(key, "")), f"{name}.{key} interpolates a variable"
    # the check can fail: a literal password is found, in an environment and in a URL
    planted = yaml.safe_load(text)
    planted["services"]["redis"]["environment"]["REDIS_PASSWORD"] = "hunter2"
    planted["services"]["code"]["environment"] = {"BORE_CATALOG_URL": "postgresql+psycopg://bore:hunter2@postgres/x"}
    assert literal_secrets(planted) == ["services.redis.environment.REDIS_PASSWORD",
                                        "services.code.environment.BORE_CATALOG_URL"]


def published(doc: dict, env: dict) -> dict[str, list[tuple[str, str, int]]]:
    """service -> [(host ip, host port, container port)] of its published ports, interpolated."""
    out = {}
    for name, svc in doc["services"].items():
        rows = []
        for p in svc.get("ports", []):
            assert isinstance(p, str), f"{name}: write ports as HOST_IP:HOST:CONTAINER strings"
            parts = compose.interpolate(p, env).split(":")
            assert len(parts) == 3, f"{name}: port {p!r} does not name the host address it binds"
            rows.append((parts[0], parts[1], int(parts[2])))
        if rows:
            out[name] = rows
    return out


def test_only_the_proxy_is_published_and_the_rest_only_on_loopback():
    env = compose.deploy_env()
    pub = published(RAW, env)
    assert list(pub) == ["proxy"] and [c for _, _, c in pub["proxy"]] == [PROXY_PORT]
    assert f"listen {PROXY_PORT} ssl;" in (ROOT / "deploy" / "nginx" / "bore.conf").read_text()
    for name in ("postgres", "minio", "redis", "webserver", "code"):
        assert "ports" not in RAW["services"][name], name
    # the opt-in override: the databases, the object store and the broker, on 127.0.0.1 only
    extra = published(EXPOSE, env)
    assert set(extra) == {"postgres", "minio", "redis"}
    assert all(ip == "127.0.0.1" for rows in extra.values() for ip, _, _ in rows)
    assert {c for rows in extra.values() for _, _, c in rows} == {5432, 9000, 9001, 6379}
    # the webserver is on no network the proxy's port leads past it: the proxy is on 'edge' alone
    assert RAW["services"]["proxy"]["networks"] == ["edge"]
    on_edge = {n for n, s in RAW["services"].items() if "edge" in s.get("networks", [])}
    assert on_edge == {"proxy", "webserver"}
    assert all(s.get("networks") for s in RAW["services"].values()), "a service on the default network"


PINNED = re.compile(r"^[a-z0-9./_-]+:(\d+\.\d+(\.\d+)?([-.][a-z0-9]+)*|RELEASE\.[0-9T-]+Z)(@sha256:[0-9a-f]{64})?$")


def test_every_image_is_pinned():
    for name, svc in RAW["services"].items():
        assert PINNED.match(svc["image"]), f"{name}: image {svc['image']!r} is not pinned to a version"
    for bad in ("minio/minio:latest", "postgres:16", "redis:7", "nginx", "bore-health:latest"):
        assert not PINNED.match(bad)  # the check can fail
    [base] = re.findall(r"^FROM (\S+)", (ROOT / "Dockerfile").read_text(), flags=re.M)
    assert PINNED.match(base), f"Dockerfile: FROM {base} is not pinned"


def test_both_compose_files_follow_the_compose_specification(tmp_path):
    exe = Path(sys.executable).parent / "check-jsonschema"
    if not exe.exists():
        pytest.skip("check-jsonschema is not installed (pip install '.[test]')")
    # as written, and as Compose reads them once .env exists (the schema ships with check-jsonschema:
    # no network needed)
    resolved = tmp_path / "resolved.yml"
    resolved.write_text(compose.interpolate(compose.COMPOSE_FILE.read_text(), compose.deploy_env()))
    r = subprocess.run([str(exe), "--builtin-schema", "vendor.compose-spec", str(compose.COMPOSE_FILE),
                        str(compose.EXPOSE_FILE), str(resolved)], capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr


# ------------------------------------------------------------------------------ bore deploy init
def deploy(*args, cwd=ROOT) -> subprocess.CompletedProcess:
    """``python3 -m pipelines.deploy`` as ``make deploy-init`` runs it: no install needed."""
    return subprocess.run([sys.executable, "-m", "pipelines.deploy", *args], cwd=cwd, capture_output=True, text=True,
                          timeout=120, env={**os.environ, "PYTHONPATH": str(ROOT)})


def test_init_writes_strong_secrets_0600_and_never_overwrites(tmp_path):
    if not shutil.which("openssl"):
        pytest.skip("no openssl (Debian package openssl) for the self-signed certificate")
    r = deploy("init", "--dir", str(tmp_path), "--hostname", "bore.range.example")
    assert r.returncode == 0, r.stderr
    env_file = tmp_path / ".env"
    assert stat.S_IMODE(env_file.stat().st_mode) == 0o600
    env = read_env(env_file)
    assert set(env) == set(SECRETS) | set(NAMES)
    values = [env[k] for k in SECRETS]
    assert len(set(values)) == len(values)  # every secret its own
    assert all(re.fullmatch(r"[A-Za-z0-9_-]{43}", v) for v in values)  # 32 random bytes, URL-safe
    for v in values:
        assert v not in r.stdout + r.stderr  # nothing printed a secret
    compose.interpolate(compose.COMPOSE_FILE.read_text(), env)  # the stack has every variable it reads
    sdir = tmp_path / "deploy" / "secrets"
    assert stat.S_IMODE(sdir.stat().st_mode) == 0o700
    assert stat.S_IMODE((sdir / "tls.key").stat().st_mode) == 0o600
    user, hashed = (sdir / "htpasswd").read_text().strip().split(":", 1)
    assert user == env["BORE_UI_USER"] and hashed.startswith("$6$")
    assert sha512_crypt(env["BORE_UI_PASSWORD"], hashed.split("$")[2]) == hashed
    o = subprocess.run(["openssl", "passwd", "-6", "-salt", hashed.split("$")[2], "-stdin"],
                       input=env["BORE_UI_PASSWORD"], capture_output=True, text=True, timeout=30)
    assert o.stdout.strip() == hashed  # the C library's SHA-512-crypt agrees with ours
    san = subprocess.run(["openssl", "x509", "-in", str(sdir / "tls.crt"), "-noout", "-ext", "subjectAltName"],
                         capture_output=True, text=True, timeout=30).stdout
    assert "bore.range.example" in san and "127.0.0.1" in san
    # again: nothing is overwritten
    before = {p: p.read_bytes() for p in [env_file, *sdir.iterdir()]}
    r2 = deploy("init", "--dir", str(tmp_path))
    assert r2.returncode == 0 and "kept" in r2.stdout
    assert {p: p.read_bytes() for p in before} == before
    # a .env that lacks a variable (an older deployment) gets only that one; its values stay
    lines = env_file.read_text().splitlines()
    env_file.write_text("\n".join(ln for ln in lines if not ln.startswith("BORE_REDIS_PASSWORD=")) + "\n")
    kept = env_file.read_text()
    assert deploy("init", "--dir", str(tmp_path)).returncode == 0
    new = read_env(env_file)
    assert env_file.read_text().startswith(kept) and new["BORE_REDIS_PASSWORD"] != env["BORE_REDIS_PASSWORD"]
    assert {k: v for k, v in new.items() if k != "BORE_REDIS_PASSWORD"} == \
        {k: v for k, v in env.items() if k != "BORE_REDIS_PASSWORD"}
    # rotate: one value replaced, the htpasswd with it, the next step said
    r3 = deploy("rotate", "BORE_UI_PASSWORD", "--dir", str(tmp_path))
    assert r3.returncode == 0 and "docker compose restart proxy" in r3.stdout
    rotated = read_env(env_file)
    assert rotated["BORE_UI_PASSWORD"] != new["BORE_UI_PASSWORD"]
    assert {k for k in rotated if rotated[k] != new[k]} == {"BORE_UI_PASSWORD"}
    h = (sdir / "htpasswd").read_text().strip().split(":", 1)[1]
    assert sha512_crypt(rotated["BORE_UI_PASSWORD"], h.split("$")[2]) == h
    assert stat.S_IMODE(env_file.stat().st_mode) == 0o600
    bad = deploy("rotate", "NOPE", "--dir", str(tmp_path))
    assert bad.returncode == 2 and bad.stderr.startswith("error: NAME: expected one of")


def test_make_deploy_init_and_the_spec_vector():
    make = (ROOT / "Makefile").read_text()
    assert re.search(r"^deploy-init:.*\n\t\$\(PYTHON\) -m pipelines\.deploy init", make, flags=re.M)
    # U. Drepper's SHA-crypt specification, test vector 1 of the SHA-512 section
    assert sha512_crypt("Hello world!", "saltstring") == ("$6$saltstring$svn8UoSVapNtMuq1ukKS4tPQd8iKwSMHWjl/O817G3uBn"
                                                         "IFNjnQJuesI68u4OTLiBFdcbYEdFCoEOfaS35inz1")


# ------------------------------------------------------------------------------ the proxy
def nginx_config(root: Path, port: int, upstream: str) -> Path:
    """deploy/nginx/bore.conf as the proxy's container holds it, with only what differs here
    replaced (each replaced text must be there exactly once): the listen port, the upstream, the
    paths of the certificate and the htpasswd. Wrapped in a main config like the image's."""
    conf = (ROOT / "deploy" / "nginx" / "bore.conf").read_text()
    for old, new in (("listen 8443 ssl;", f"listen 127.0.0.1:{port} ssl;"),
                     ("set $dagster http://webserver:3000;", f"set $dagster http://{upstream};"),
                     ("/etc/nginx/certs/tls.crt", str(root / "tls.crt")),
                     ("/etc/nginx/certs/tls.key", str(root / "tls.key")),
                     ("/etc/nginx/htpasswd", str(root / "htpasswd"))):
        assert conf.count(old) == 1, f"deploy/nginx/bore.conf: expected {old!r} once"
        conf = conf.replace(old, new)
    (root / "bore.conf").write_text(conf)
    tmp = root / "tmp"
    tmp.mkdir(mode=0o777)
    os.chmod(tmp, 0o777)
    main = root / "nginx.conf"
    main.write_text(f"worker_processes 1;\npid {root}/nginx.pid;\nerror_log {root}/error.log warn;\n"
                    f"events {{ worker_connections 64; }}\nhttp {{\n  access_log off;\n"
                    + "".join(f"  {k}_temp_path {tmp}/{k};\n" for k in ("client_body", "proxy", "fastcgi", "uwsgi",
                                                                          "scgi"))
                    + f"  include {root}/bore.conf;\n}}\n")
    return main


def _get(url: str, ctx, auth: str | None = None) -> tuple[int, bytes]:
    req = urllib.request.Request(url, headers={"Authorization": f"Basic {b64encode(auth.encode()).decode()}"}
                                 if auth else {})
    try:
        with urllib.request.urlopen(req, context=ctx, timeout=10) as resp:
            return resp.status, resp.read()
    except urllib.error.HTTPError as exc:
        return exc.code, exc.read()


@pytest.mark.dagster
def test_proxy_refuses_without_credentials_in_front_of_dagster_webserver(tmp_path):
    nginx = shutil.which("nginx") or ("/usr/sbin/nginx" if Path("/usr/sbin/nginx").exists() else None)
    if not nginx:
        pytest.skip("nginx is not installed (Debian package nginx; make system-deps installs it)")
    if not shutil.which("openssl"):
        pytest.skip("no openssl (Debian package openssl)")
    from pipelines.dagster.celery_local import Process, free_port

    work = tmp_path / "deploy"
    work.mkdir()
    assert deploy("init", "--dir", str(work)).returncode == 0
    env = read_env(work / ".env")
    # like /etc/nginx in the image: a folder nginx's worker (another user) can enter, outside pytest's
    # 0700 temporary folders
    root = Path(tempfile.mkdtemp(prefix="bore-nginx-"))
    os.chmod(root, 0o755)
    for name in ("htpasswd", "tls.crt", "tls.key"):
        shutil.copy2(work / "deploy" / "secrets" / name, root / name)  # modes kept (htpasswd 0644, key 0600)
    (tmp_path / "defs.py").write_text("import dagster as dg\ndefs = dg.Definitions()\n")
    web_port, proxy_port = free_port(), free_port()
    conf = nginx_config(root, proxy_port, f"127.0.0.1:{web_port}")
    t = subprocess.run([nginx, "-t", "-c", str(conf), "-p", str(root), "-e", "stderr"], capture_output=True,
                       text=True, timeout=60)
    assert t.returncode == 0, t.stderr
    broken = root / "broken.conf"
    broken.write_text(conf.read_text().replace("include", "inclde"))
    assert subprocess.run([nginx, "-t", "-c", str(broken), "-p", str(root), "-e", "stderr"], capture_output=True,
                          timeout=60).returncode != 0  # nginx -t can fail
    home = tmp_path / "dagster_home"
    home.mkdir()
    web = Process("webserver", [str(Path(sys.executable).parent / "dagster-webserver"), "-h", "127.0.0.1", "-p",
                                str(web_port), "-f", str(tmp_path / "defs.py")],
                  {**os.environ, "DAGSTER_HOME": str(home)}, tmp_path, tmp_path / "webserver.log")
    proxy = Process("nginx", [nginx, "-c", str(conf), "-p", str(root), "-e", "stderr", "-g", "daemon off;"],
                    dict(os.environ), tmp_path, tmp_path / "nginx.log")
    try:
        ctx = ssl.create_default_context(cafile=str(root / "tls.crt"))  # verified: the init's certificate
        url = f"https://localhost:{proxy_port}/"
        good = f"{env['BORE_UI_USER']}:{env['BORE_UI_PASSWORD']}"
        deadline = time.monotonic() + 120
        while True:
            try:
                status, body = _get(url, ctx, good)
                if status == 200:
                    break
            except (urllib.error.URLError, ConnectionError, OSError):
                status = None
            assert web.alive() and proxy.alive(), web.tail() + proxy.tail()
            assert time.monotonic() < deadline, f"no 200 through the proxy (last {status}): {web.tail()}"
            time.sleep(0.5)
        assert b"dagster" in body.lower()  # the webserver's page, through the proxy
        status, body = _get(url, ctx)
        assert status == 401 and b"dagster" not in body.lower()
        assert _get(url, ctx, f"{env['BORE_UI_USER']}:wrong")[0] == 401
        assert _get(f"https://localhost:{proxy_port}/graphql", ctx)[0] == 401  # the API too
        assert _get(url, ctx, good)[0] == 200
        # plain HTTP to the TLS port: redirected to https, never served
        plain = http.client.HTTPConnection("127.0.0.1", proxy_port, timeout=10)
        plain.request("GET", "/")
        resp = plain.getresponse()
        assert resp.status == 301 and resp.getheader("Location", "").startswith("https://")
        assert b"dagster" not in resp.read().lower()
        plain.close()
    finally:
        proxy.stop()
        web.stop()
        shutil.rmtree(root, ignore_errors=True)


# ------------------------------------------------------------------------------ redis
def test_redis_refuses_a_client_without_its_password(tmp_path):
    if not shutil.which("redis-server"):
        pytest.skip("no redis-server (Debian package redis-server)")
    import redis

    from pipelines.dagster.celery_local import local_redis

    with local_redis(tmp_path) as url:
        r = redis.Redis.from_url(url)
        assert r.ping() and r.set("k", "v")
        host_port = url.rsplit("@", 1)[1]
        anon = redis.Redis.from_url(f"redis://{host_port}")
        with pytest.raises(redis.exceptions.AuthenticationError):
            anon.get("k")
        wrong = redis.Redis.from_url(f"redis://:wrong@{host_port}")
        with pytest.raises(redis.exceptions.AuthenticationError):
            wrong.ping()
        # the password is in redis-server's config file, not on its command line (ps shows that)
        pid = r.info("server")["process_id"]
        password = url.split("@")[0].rsplit(":", 1)[1]
        assert password not in Path(f"/proc/{pid}/cmdline").read_bytes().decode(errors="replace")
        # the compose service does the same: the password from the environment into a config file
        entry = " ".join(RAW["services"]["redis"]["entrypoint"])
        assert "requirepass" in entry and "$$REDIS_PASSWORD" in entry and "--requirepass" not in entry


@pytest.mark.e2e  # the `bore` command end to end
def test_deploy_catalog_refuses_without_what_it_needs(tmp_path):
    from typer.testing import CliRunner

    from pipelines.cli import app

    run = lambda env: CliRunner().invoke(app, ["deploy", "catalog"], env=env)  # noqa: E731
    pg = "postgresql+psycopg://bore:x@127.0.0.1:1/bore_catalog"
    for env, said in (({"BORE_CATALOG_URL": ""}, "BORE_CATALOG_URL: expected the PostgreSQL catalog's URL"),
                      ({"BORE_CATALOG_URL": f"sqlite:///{tmp_path}/c.sqlite"}, "got sqlite:..."),
                      ({"BORE_CATALOG_URL": pg, "BORE_CATALOG_READER_PASSWORD": ""},
                       "BORE_CATALOG_READER_PASSWORD: expected the reader's password"),
                      ({"BORE_CATALOG_URL": pg, "BORE_CATALOG_READER_PASSWORD": "p", "BORE_READ_ONLY": "1"},
                       "BORE_READ_ONLY is set")):
        r = run(env)
        assert r.exit_code == 2 and said in r.output and len(r.output.strip().splitlines()) == 1, r.output
    assert not (tmp_path / "c.sqlite").exists()
