"""docker-compose.yml as the tests read it: the raw file, and the file after Compose's variable
interpolation with a ``.env`` such as ``bore deploy init`` writes (``${VAR}``, ``${VAR:-default}``,
``${VAR:?message}``, ``$$`` for a literal ``$``), so that URLs holding secrets parse as they will."""
from __future__ import annotations

import re
from pathlib import Path

import yaml

ROOT = Path(__file__).resolve().parents[1]
COMPOSE_FILE = ROOT / "docker-compose.yml"
EXPOSE_FILE = ROOT / "docker-compose.expose.yml"

_VAR = re.compile(r"\$(\$|\{([A-Za-z_][A-Za-z0-9_]*)(?:(:?[-?])([^}]*))?\})")


class Unset(Exception):
    """A ``${VAR:?message}`` whose variable is not set: what ``docker compose`` stops with."""


def interpolate(text: str, env: dict[str, str]) -> str:
    def sub(m: re.Match) -> str:
        if m.group(1) == "$":
            return "$"
        name, op, arg = m.group(2), m.group(3), m.group(4)
        value = env.get(name)
        empty = value is None or (op is not None and op.startswith(":") and value == "")
        if op in (":?", "?") and empty:
            raise Unset(f"{name}: {arg}")
        if op in (":-", "-") and empty:
            return arg
        return value or ""
    return _VAR.sub(sub, text)


def deploy_env() -> dict[str, str]:
    """A .env's variables as ``bore deploy init`` makes them (fresh secrets)."""
    from pipelines.deploy import NAMES, SECRETS, new_secret

    return {**NAMES, **{k: new_secret() for k in SECRETS}}


def load(path: Path = COMPOSE_FILE, env: dict[str, str] | None = None) -> dict:
    """The compose file parsed; interpolated with ``env`` when given."""
    text = path.read_text()
    return yaml.safe_load(interpolate(text, env) if env is not None else text)
