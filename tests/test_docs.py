"""The README and docs/ say what is true: their links resolve, the views they name are a real store's,
and the README's runnable examples run.

A ```` ```sh ```` block of the README is *runnable* when the line before its fence is
``<!-- runnable -->``. The runnable blocks run in order, in one temporary folder (so the worked
example's store is there for its queries), with ``.venv/bin/bore`` replaced by this interpreter's
``bore`` and ``--frames N`` by ``--frames 60``. The store they leave is the real store the view
checks open.
"""
from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import duckdb
import pytest

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
PAGES = [README, *DOCS]
VIEWS_DOC = ROOT / "docs" / "views.md"
RUNNABLE = "<!-- runnable -->"
FRAMES = 60

FENCE = re.compile(r"^(```+|~~~+)")
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)")


def _prose(text: str, inline_code: bool = False) -> str:
    """The text outside fenced code blocks and (unless ``inline_code``) inline code spans."""
    out, fence = [], None
    for line in text.splitlines():
        m = FENCE.match(line.strip())
        if fence:
            if m and line.strip().startswith(fence):
                fence = None
            continue
        if m:
            fence = m.group(1)
            continue
        out.append(line if inline_code else re.sub(r"`[^`]*`", "", line))
    return "\n".join(out)


def _slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*]", "", heading.strip().lower())
    text = re.sub(r"[^\w\- ]", "", text)
    return text.replace(" ", "-")


def _anchors(page: Path) -> set[str]:
    heads = [line.lstrip("#").strip() for line in _prose(page.read_text("utf-8"), inline_code=True).splitlines()
             if re.match(r"^#{1,6} ", line)]
    seen: dict[str, int] = {}
    out = set()
    for h in heads:
        s = _slug(h)
        out.add(s if s not in seen else f"{s}-{seen[s]}")
        seen[s] = seen.get(s, 0) + 1
    return out


def _blocks(text: str, lang: str = "sh") -> list[tuple[bool, str]]:
    """(runnable, body) of every ```lang block of ``text``."""
    lines, out, i = text.splitlines(), [], 0
    while i < len(lines):
        if lines[i].strip() == f"```{lang}":
            runnable = i > 0 and lines[i - 1].strip() == RUNNABLE
            j = i + 1
            while j < len(lines) and lines[j].strip() != "```":
                j += 1
            out.append((runnable, "\n".join(lines[i + 1:j])))
            i = j
        i += 1
    return out


def _sql_views(text: str) -> set[str]:
    """The relations that the SQL of the ``bore query`` commands in ``text``'s sh blocks reads."""
    names = set()
    for _, body in _blocks(text):
        for sql in re.findall(r'bore query[^"]*"([^"]*)"', body):
            names |= set(re.findall(r"\b(?:FROM|JOIN)\s+([A-Za-z_]\w*)", sql))
    return names


def _views_table() -> list[str]:
    """The first column of the views table of docs/views.md (the table whose header is ``| view |``)."""
    names, inside = [], False
    for line in VIEWS_DOC.read_text("utf-8").splitlines():
        if line.startswith("| view |"):
            inside = True
            continue
        if inside:
            if not line.startswith("|"):
                break
            cell = line.split("|")[1].strip()
            if set(cell) <= set("-: "):
                continue
            names += re.findall(r"`([^`]+)`", cell)
    return names


def _columns_list() -> dict[str, list[str]]:
    """The ``- `view`: a, b, c`` lines under docs/views.md's *Columns* heading."""
    text = VIEWS_DOC.read_text("utf-8")
    section = text.split("\n## Columns", 1)[1].split("\n## ", 1)[0]
    return {m[1]: [c.strip() for c in m[2].split(",")]
            for m in re.finditer(r"^- `(\w+)`: (.+)$", section, flags=re.M)}


# ------------------------------------------------------------------ links

@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_relative_link_resolves(page):
    text = _prose(page.read_text("utf-8"))
    bad = []
    for target in LINK.findall(text):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):  # http:, https:, mailto:
            continue
        path, _, anchor = target.partition("#")
        dest = (page.parent / path).resolve() if path else page
        if not dest.exists():
            bad.append(f"{target}: no file {dest}")
        elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest):
            bad.append(f"{target}: no heading #{anchor} in {dest.name} (has {sorted(_anchors(dest))})")
    assert not bad, f"{page.name}: " + "; ".join(bad)


def test_the_link_checker_catches_a_broken_link(tmp_path):
    page = tmp_path / "p.md"
    page.write_text("# Top\n[ok](#top) [bad](#nowhere) [gone](missing.md) `[code](ignored.md)`\n"
                    "```sh\n# not a heading [x](fenced.md)\n```\n## Set `BORE_X` (env)\n", "utf-8")
    text = _prose(page.read_text("utf-8"))
    targets = LINK.findall(text)
    assert targets == ["#top", "#nowhere", "missing.md"]
    assert _anchors(page) == {"top", "set-bore_x-env"}
    assert _slug("Stage settings (`--config`, `BORE_CONFIG`)") == "stage-settings---config-bore_config"


def test_the_readme_leads_to_every_docs_page_and_keeps_the_two_commands():
    text = README.read_text("utf-8")
    linked = {(README.parent / t.partition("#")[0]).resolve() for t in LINK.findall(_prose(text))}
    assert [p.name for p in DOCS if p.resolve() not in linked] == []
    assert "make demo" in text and "make test" in text and "make test-fast" in text
    assert len(text.splitlines()) <= 260, "the README leads; reference goes to docs/"


# ------------------------------------------------------------------ the README's runnable examples

def _bore() -> str:
    exe = Path(sys.executable).with_name("bore")
    return str(exe) if exe.exists() else f"{sys.executable} -m pipelines.cli"


@pytest.fixture(scope="module")
def example(tmp_path_factory):
    """The README's runnable blocks, run in order in one folder: [(block, completed process)], folder."""
    work = tmp_path_factory.mktemp("readme")
    env = {k: v for k, v in os.environ.items() if not k.startswith("BORE_")}
    env["PYTHONPATH"] = str(ROOT)
    done = []
    for runnable, body in _blocks(README.read_text("utf-8")):
        if not runnable:
            continue
        script = body.replace(".venv/bin/bore", _bore())
        script = re.sub(r"--frames \d+", f"--frames {FRAMES}", script)
        proc = subprocess.run(["bash", "-e", "-o", "pipefail", "-c", script], cwd=work, env=env,
                              capture_output=True, text=True, timeout=300)
        done.append((body, proc))
        if proc.returncode:
            break
    return done, work


@pytest.mark.e2e  # the README's commands in a fresh folder
def test_the_readmes_runnable_blocks_run(example):
    done, _ = example
    assert len(done) >= 3, "the worked example's blocks are marked <!-- runnable -->"
    for body, proc in done:
        assert proc.returncode == 0, f"{body}\nexit {proc.returncode}\n{proc.stdout[-2000:]}\n{proc.stderr[-2000:]}"
    ingest = next(proc for body, proc in done if "bore ingest" in body)
    assert "0 failed" in ingest.stdout
    queries = next(proc for body, proc in done if "bore query" in body)
    assert "upper_rail" in queries.stdout and "run_id,z_mm,s_mm,region,deviation_um" in queries.stdout


@pytest.fixture(scope="module")
def store_views(example):
    """{view: [columns]} of the store the worked example made, as `bore query` and bore.duckdb see it."""
    done, work = example
    assert done and all(p.returncode == 0 for _, p in done), "the README's runnable blocks failed"
    from storage.open import open_store

    root = work / "bore-store"
    con = open_store(root).connect()
    try:
        names = [r[0] for r in con.execute(
            "SELECT view_name FROM duckdb_views() WHERE NOT internal ORDER BY 1").fetchall()]
        views = {n: [r[0] for r in con.execute(f'DESCRIBE "{n}"').fetchall()] for n in names}
    finally:
        con.close()
    user = duckdb.connect(str(root / "bore.duckdb"), read_only=True)
    try:
        user_names = [r[0] for r in user.execute(
            "SELECT view_name FROM duckdb_views() WHERE NOT internal ORDER BY 1").fetchall()]
    finally:
        user.close()
    assert user_names == names, "bore.duckdb has the same views as the store's own connection"
    return views


@pytest.mark.e2e  # the README's commands in a fresh folder
def test_the_views_table_names_exactly_the_stores_views(store_views):
    table = _views_table()
    assert len(table) == len(set(table)), f"a view twice in docs/views.md: {table}"
    assert sorted(table) == sorted(store_views), (
        f"in docs/views.md but not in the store: {sorted(set(table) - set(store_views))}; "
        f"in the store but not in docs/views.md: {sorted(set(store_views) - set(table))}")


@pytest.mark.e2e  # the README's commands in a fresh folder
def test_the_column_lists_are_the_stores(store_views):
    listed = _columns_list()
    assert sorted(listed) == sorted(store_views)
    wrong = {v: (cols, store_views[v]) for v, cols in listed.items() if cols != store_views[v]}
    assert not wrong, "docs/views.md columns differ from DESCRIBE (listed, real): " + repr(wrong)


@pytest.mark.e2e  # the README's commands in a fresh folder
@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_view_an_example_query_names_exists(page, store_views):
    named = _sql_views(page.read_text("utf-8"))
    if page == README:
        assert {"region_summary", "wear_trends", "deviation", "runs"} <= named, named
    assert named <= set(store_views), f"{page.name}: no such view: {sorted(named - set(store_views))}"


# ------------------------------------------------------------------ settings

def test_every_stage_setting_and_variable_is_in_docs_settings():
    from dataclasses import fields

    from pipelines import settings as settings_module
    from pipelines.config import PipelineConfig

    text = (ROOT / "docs" / "settings.md").read_text("utf-8")
    table = text.split("| stage | setting |", 1)[1].split("\n\n", 1)[0]
    documented, stage = set(), None
    for line in table.splitlines()[2:]:
        cells = [c.strip() for c in line.split("|")[1:-1]]
        stage = cells[0] or stage
        documented |= {(stage, name) for name in re.findall(r"`(\w+)`", cells[1])}
    expected = {("run reader", "min_points_per_frame")}
    for f in fields(PipelineConfig):  # every stage section, whichever a later change adds
        if f.name != "min_points_per_frame":
            expected |= {(f.name, g.name) for g in fields(f.default_factory())}
    assert sorted(expected - documented) == [], "stage settings missing from docs/settings.md"
    assert sorted(documented - expected) == [], "docs/settings.md names settings the code does not have"
    variables = set(re.findall(r"BORE_[A-Z0-9_]+", settings_module.__doc__ or ""))
    assert variables and {v for v in variables if f"`{v}`" not in text} == set()
