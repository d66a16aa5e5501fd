"""Settings: every BORE_* variable is read in pipelines/settings.py, and only there."""
import re
from pathlib import Path

from pipelines.settings import VARIABLES, Settings, open_catalog, open_store, store_location

ROOT = Path(__file__).resolve().parents[1]


def test_variables_become_typed_settings_and_empty_means_unset():
    s = Settings.from_env({"BORE_STORE": "/data/store", "BORE_CATALOG_URL": "", "BORE_DEBUG": "0",
                           "BORE_INBOX": "/inbox", "AWS_DEFAULT_REGION": "eu-west-1", "AWS_REGION": "eu-north-1"})
    assert (s.store, s.inbox, s.catalog_url, s.debug) == ("/data/store", "/inbox", None, False)
    assert s.s3_region == "eu-north-1"  # AWS_REGION wins over AWS_DEFAULT_REGION, as in the AWS SDKs
    assert Settings.from_env({"BORE_DEBUG": "yes"}).debug is True
    assert Settings.from_env({}) == Settings()


def test_an_option_beats_the_setting_and_s3_urls_survive_pathlib():
    s = Settings(store="/from/env")
    assert store_location("/from/option", s) == "/from/option"
    assert store_location(None, s) == "/from/env"
    assert store_location(Path("s3://bucket/prefix"), s) == "s3://bucket/prefix"


def test_catalog_defaults_to_sqlite_in_the_store(tmp_path):
    store = open_store(tmp_path / "st", Settings())
    cat = open_catalog(store, Settings())
    assert cat.url == f"sqlite:///{tmp_path / 'st' / 'catalog.sqlite'}"
    other = open_catalog(tmp_path / "st", Settings(catalog_url=f"sqlite:///{tmp_path / 'c.db'}"))
    assert other.url.endswith("c.db")


def test_no_other_module_reads_a_bore_variable():
    readers = set()
    for path in ROOT.glob("*/**/*.py"):
        if ".venv" in path.parts or path.parts[len(ROOT.parts)] in ("tests", "build"):
            continue
        text = path.read_text()
        if re.search(r"""environ(?:\.get)?[\(\[]\s*["']BORE_""", text) or re.search(r"getenv\(\s*[\"']BORE_", text):
            readers.add(str(path.relative_to(ROOT)))
    assert readers == set(), readers
    assert all(v.startswith(("BORE_", "AWS_")) for v in VARIABLES)


def test_bore_limits_is_honoured_by_every_door(tmp_path, monkeypatch):
    from pipelines.fleet import EXAMPLE_LIMITS, load_limits

    mine = tmp_path / "mine.toml"
    mine.write_text(EXAMPLE_LIMITS.read_text())
    assert load_limits(tmp_path).source == str(EXAMPLE_LIMITS)
    monkeypatch.setenv("BORE_LIMITS", str(mine))
    assert load_limits(tmp_path).source == str(mine)  # ingest, refresh, report and the demo call this
    assert load_limits(tmp_path, EXAMPLE_LIMITS).source == str(EXAMPLE_LIMITS)  # an option beats the setting


def test_a_stage_section_that_is_not_an_object_is_refused_naming_the_file_and_section(tmp_path):
    """A section given as a list, a number, a string or false was read as the stage's defaults (an
    empty one) or failed with Python's words; it is refused naming the file and the section. Absent or
    null still means the defaults."""
    import json

    import pytest

    from analytics.errors import ConfigError
    from pipelines.config import PipelineConfig, load_pipeline_config

    f = tmp_path / "settings.json"
    for section in ("registration", "deviation", "events", "size", "straightness"):
        for bad in ([], [1], 0, 3, "grid", False, True):
            f.write_text(json.dumps({section: bad}))
            with pytest.raises(ConfigError) as err:
                load_pipeline_config(f)
            msg = str(err.value)
            assert str(f) in msg and f"field '{section}'" in msg and "expected an object" in msg, msg
        f.write_text(json.dumps({section: None}))
        assert load_pipeline_config(f) == PipelineConfig()
    assert load_pipeline_config(None) == PipelineConfig.from_dict({})


def test_a_setting_of_the_wrong_type_is_refused_naming_the_file_and_the_field(tmp_path):
    """A whole number given as 7.5, "7" or true, a number as true or "0.75", text as a number: each
    was passed on to the stage (7.5 terms, a bool overlap) or failed with Python's words; it is
    refused naming the file and the field, while a whole number where a float is expected stays
    valid."""
    import json

    import pytest

    from analytics.errors import ConfigError
    from pipelines.config import load_pipeline_config

    f = tmp_path / "settings.json"
    bad = [("registration", "grid_difference_terms", 7.5, "a whole number"),
           ("registration", "grid_wear_terms", "5", "a whole number"),
           ("registration", "refine_iterations", True, "a whole number"),
           ("registration", "overlap", True, "a number"),
           ("registration", "overlap", "0.75", "a number"),
           ("registration", "method", 3, "text"),
           ("deviation", "bin_mm", [1.0], "a number"),
           ("deviation", "min_points_per_bin", 2.5, "a whole number"),
           ("straightness", "end_frames", 11.0, "a whole number")]
    for section, key, value, kind in bad:
        f.write_text(json.dumps({section: {key: value}}))
        with pytest.raises(ConfigError) as err:
            load_pipeline_config(f)
        msg = str(err.value)
        assert str(f) in msg and f"field '{section}.{key}'" in msg and f"expected {kind}" in msg, msg
    f.write_text(json.dumps({"registration": {"overlap": 1, "grid_difference_terms": 0}, "deviation": {"bin_mm": 2}}))
    cfg = load_pipeline_config(f)
    assert cfg.registration.overlap == 1 and cfg.deviation.bin_mm == 2
