"""Third-party tools the viewer and portability tests run, installed once into ``.cache/`` (ignored by
git) and reused between runs: DuckDB in venvs of its own (PyPI), npm packages (three.js, the Khronos
glTF validator, playwright-core), Debian's Chromium and CloudCompare. Each helper skips the test with
the reason when the tool cannot be had (no network to the registry, the Debian package missing).

``rm -rf .cache`` makes the next run install everything afresh (the "newest" DuckDB venv, for one,
is the newest at the time it was created).
"""
from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
CACHE = REPO / ".cache"

#: How every test starts Debian's Chromium: this machine's closed network otherwise makes it hang on
#: its background connections (a new empty --user-data-dir is added per start).
CHROMIUM = "/usr/bin/chromium"
CHROMIUM_ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                 "--disable-background-networking", "--disable-component-update", "--disable-sync"]


def _last_line(text: str) -> str:
    lines = [x for x in text.strip().splitlines() if x.strip()]
    return lines[-1] if lines else "(no output)"


def _build_once(target: Path, build) -> Path:
    """``target`` built by ``build(tmp)`` into a temporary sibling, then renamed into place (two test
    processes at once: the second rename loses, and both use the one that won)."""
    if target.exists():
        return target
    target.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=target.parent, prefix=f".{target.name}."))
    try:
        build(tmp)
        try:
            os.rename(tmp, target)
        except OSError:
            if not target.exists():
                raise
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return target


def duckdb_spec() -> tuple[str, str]:
    """The ``duckdb`` requirement of pyproject.toml (``>=1.0,<3``) and its lowest version (``1.0``)."""
    text = (REPO / "pyproject.toml").read_text()
    m = re.search(r'"duckdb(>=([0-9.]+)[^"]*)"', text)
    assert m, "pyproject.toml names no duckdb>=... requirement"
    return m.group(1), m.group(2)


def duckdb_python(which: str) -> Path:
    """A Python with DuckDB ``which`` = ``lowest`` (the lower bound of pyproject's pin) or ``newest``
    (the newest release the pin allows, when the venv was made), in ``.cache/duckdb/``."""
    spec, low = duckdb_spec()
    req = f"duckdb=={low}" if which == "lowest" else f"duckdb{spec}"
    name = f"venv-{which}-" + re.sub(r"[^0-9A-Za-z.]+", "_", req)

    def build(tmp: Path) -> None:
        subprocess.run([sys.executable, "-m", "venv", str(tmp)], check=True, capture_output=True)
        r = subprocess.run([str(tmp / "bin" / "python"), "-m", "pip", "install", "--quiet",
                            "--disable-pip-version-check", req], capture_output=True, text=True, timeout=600)
        if r.returncode:
            pytest.skip(f"could not install {req} from PyPI into a venv: {_last_line(r.stderr)}")
        # the venv was made at tmp: its scripts name that path, its python does not care
    return _build_once(CACHE / "duckdb" / name, build) / "bin" / "python"


def npm_modules(*packages: str) -> Path:
    """``node_modules`` with ``packages`` (npm names, ``name@range``), in ``.cache/npm/``."""
    for tool in ("node", "npm"):
        if shutil.which(tool) is None:
            pytest.skip(f"{tool} is not installed (Debian's nodejs and npm)")
    name = re.sub(r"[^0-9A-Za-z.]+", "_", "+".join(sorted(packages)))

    def build(tmp: Path) -> None:
        (tmp / "package.json").write_text('{"name": "bore-test-tools", "private": true}\n')
        r = subprocess.run(["npm", "install", "--no-audit", "--no-fund", "--loglevel=error", *packages],
                           cwd=tmp, capture_output=True, text=True, timeout=900)
        if r.returncode:
            pytest.skip(f"could not install {' '.join(packages)} from the npm registry: {_last_line(r.stderr)}")
    return _build_once(CACHE / "npm" / name, build) / "node_modules"


def chromium() -> str:
    """Debian's Chromium, or skip."""
    if not os.access(CHROMIUM, os.X_OK):
        pytest.skip(f"{CHROMIUM} is missing (Debian package chromium: make system-deps installs it)")
    return CHROMIUM


def cloudcompare() -> str:
    """Debian's CloudCompare command line, or skip."""
    exe = shutil.which("CloudCompare")
    if exe is None:
        pytest.skip("CloudCompare is missing (Debian package cloudcompare: make system-deps installs it)")
    return exe
