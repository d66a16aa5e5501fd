"""The stage settings of the processing path (registration, deviation, run reader), loaded once.

A settings file is JSON overriding any default, e.g.
``{"registration": {"method": "icp"}, "deviation": {"bin_mm": 2.0}}``; the effective configuration,
its hash and the software versions are stored with every run's results.
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import MISSING, asdict, dataclass, field, fields
from pathlib import Path

from analytics.boresize import SizeConfig
from analytics.deviation import DeviationConfig
from analytics.errors import BoreError, ConfigError
from analytics.events import EventConfig
from analytics.registration import RegistrationConfig
from analytics.straightness import StraightnessConfig
from sensors.runformat import MIN_POINTS_PER_FRAME


#: a setting's default type -> (what to say, what it accepts): never a bool for a number, a whole
#: number where a float is expected
_SETTING_TYPES = {bool: ("true or false", lambda v: isinstance(v, bool)),
                  int: ("a whole number", lambda v: isinstance(v, int) and not isinstance(v, bool)),
                  float: ("a number", lambda v: isinstance(v, (int, float)) and not isinstance(v, bool)),
                  str: ("text", lambda v: isinstance(v, str))}


@dataclass(frozen=True)
class PipelineConfig:
    """Effective configuration of every stage; stored with each run's results."""

    registration: RegistrationConfig = field(default_factory=RegistrationConfig)
    deviation: DeviationConfig = field(default_factory=DeviationConfig)
    min_points_per_frame: int = MIN_POINTS_PER_FRAME
    events: EventConfig = field(default_factory=EventConfig)
    size: SizeConfig = field(default_factory=SizeConfig)
    straightness: StraightnessConfig = field(default_factory=StraightnessConfig)

    def __post_init__(self):
        n = self.min_points_per_frame
        if isinstance(n, bool) or not isinstance(n, int) or n < 1:
            raise ConfigError(f"expected a whole number >= 1, got {n!r}", field="min_points_per_frame")

    def as_dict(self) -> dict:
        return asdict(self)

    def hash(self) -> str:
        """Short, stable hash of the configuration (changes when any setting changes)."""
        return hashlib.sha256(json.dumps(self.as_dict(), sort_keys=True).encode()).hexdigest()[:16]

    @classmethod
    def from_dict(cls, doc: dict) -> "PipelineConfig":
        if not isinstance(doc, dict):
            raise ConfigError(f"expected a JSON object of stage settings, got {type(doc).__name__}")
        unknown = set(doc) - {"registration", "deviation", "min_points_per_frame", "events", "size",
                            "straightness"}
        if unknown:
            raise ConfigError(f"unknown setting(s) {sorted(unknown)}; expected registration, deviation, "
                              "min_points_per_frame, events, size, straightness")
        def section(name: str, stage) -> dict:
            # absent or null: the stage's defaults; anything else must be an object of settings, each
            # of the type of its default (a whole number where the default is one, never a bool for a
            # number, a number for a float, text for text)
            value = doc.get(name)
            if value is None:
                return {}
            if not isinstance(value, dict):
                raise ConfigError(f"expected an object of {name} settings, got {type(value).__name__} {value!r:.40}",
                                  field=name)
            defaults = {f.name: f.default for f in fields(stage) if f.default is not MISSING}
            for key, v in value.items():
                kind, accepts = _SETTING_TYPES.get(type(defaults.get(key)), (None, None))
                if accepts is not None and not accepts(v):
                    raise ConfigError(f"expected {kind}, got {type(v).__name__} {v!r:.40}", field=f"{name}.{key}")
            return value

        reg = {k: v for k, v in section("registration", RegistrationConfig).items() if k != "step_rule_effective"}
        try:
            return cls(RegistrationConfig(**reg), DeviationConfig(**section("deviation", DeviationConfig)),
                       doc.get("min_points_per_frame", MIN_POINTS_PER_FRAME),
                       EventConfig(**section("events", EventConfig)), SizeConfig(**section("size", SizeConfig)),
                       StraightnessConfig(**section("straightness", StraightnessConfig)))
        except (TypeError, AttributeError) as exc:
            raise ConfigError(f"unknown or malformed setting: {exc}") from None


def load_pipeline_config(path: str | os.PathLike | None) -> PipelineConfig:
    """The stage settings in ``path`` (JSON), or the defaults when ``path`` is None. Errors name the file."""
    if path is None:
        return PipelineConfig()
    p = Path(path)
    try:
        doc = json.loads(p.read_text())
    except FileNotFoundError:
        raise ConfigError("settings file not found", file=str(p)) from None
    except (OSError, UnicodeDecodeError, ValueError) as exc:
        raise ConfigError(f"cannot read the settings: {exc}", file=str(p)) from None
    try:
        return PipelineConfig.from_dict(doc)
    except BoreError as exc:
        raise exc.with_file(str(p))
