"""The user documentation: the README's size and generated table, the docs site's strict
build, the notebooks' imports, and no narration of the project's development in what users
read (README, docs, notebooks, benchmarks, the package)."""

import importlib.util
import json
import os
import pathlib
import re
import subprocess
import sys

import pytest

from benchmarks import headline

ROOT = pathlib.Path(__file__).resolve().parents[1]
README_MAX_BYTES = 12_000

# what users read: scanned for narration of development
SCANNED = ("README.md", "CHANGELOG.md", "mkdocs.yml", "docs", "notebooks", "benchmarks", "jaxhydro")
TEXT_SUFFIXES = {".py", ".md", ".json", ".ipynb", ".yml", ".yaml", ".toml", ".txt", ".cfg"}
SKIPPED_PARTS = {"__pycache__", ".ipynb_checkpoints"}

ORDINAL = (r"(?:first|second|third|fourth|fifth|sixth|seventh|eighth|ninth|tenth|eleventh|twelfth|"
           r"thirteenth|fourteenth|fifteenth|sixteenth|seventeenth|eighteenth|nineteenth|twentieth|"
           r"twenty-\w+|thirtieth|\d+(?:st|nd|rd|th))")  # fmt: skip
FORBIDDEN = {
    "numbered work period": re.compile(rf"\b{ORDINAL}[ -]session\b|\bsessions? \d+", re.I),
    "'session'": re.compile(r"\bsession\b", re.I),
    "'VM'": re.compile(r"\bVMs?\b"),
    "'work period'": re.compile(r"\bwork periods?\b", re.I),
    "a machine's phase": re.compile(
        r"\b(?:slow|slower|fast|faster|usual|same)[- ]phase\b|\bZen \d\b", re.I
    ),
    # a commit hash: 7-40 hex digits, with a letter and a digit, after "at" or "commit"
    "a commit hash": re.compile(
        r"\b(?:at|commit)\s+(?=[0-9a-f]*[a-f])(?=[0-9a-f]*\d)[0-9a-f]{7,40}\b", re.I
    ),
}
# pytest's own API: its "session" scope, its session hooks' argument and attributes
PYTEST_SESSION = re.compile(
    r"""scope\s*=\s*["']session["']|def pytest_\w+\(\s*session\b|\bsession\.[a-z_]\w*"""
)


def _files():
    for name in SCANNED:
        path = ROOT / name
        if path.is_file():
            yield path
        elif path.is_dir():
            for p in sorted(path.rglob("*")):
                if p.is_file() and p.suffix in TEXT_SUFFIXES and not SKIPPED_PARTS & set(p.parts):
                    yield p


def _lines(path: pathlib.Path):
    """(where, text) of each line a reader sees: a notebook's cells, a file's lines."""
    text = path.read_text(errors="replace")
    if path.suffix == ".ipynb":
        for i, cell in enumerate(json.loads(text)["cells"]):
            for j, line in enumerate("".join(cell["source"]).splitlines(), 1):
                yield f"cell {i} line {j}", line
    else:
        for j, line in enumerate(text.splitlines(), 1):
            yield f"line {j}", line


def narration(path: pathlib.Path) -> list[str]:
    """Every line of `path` that narrates development: 'where: (what) text'."""
    found = []
    for where, line in _lines(path):
        for what, pattern in FORBIDDEN.items():
            hits = list(pattern.finditer(line))
            if what == "'session'" and hits and PYTEST_SESSION.search(line):
                rest = PYTEST_SESSION.sub(
                    "", line
                )  # the API's uses removed: what is left must be clean
                hits = list(pattern.finditer(rest))
            if hits:
                found.append(f"{where}: ({what}) {line.strip()[:160]}")
                break
    return found


def test_the_narration_patterns():
    """The patterns catch the narration they are for, and not pytest's API or plain prose."""
    bad = ["as on the twelfth session's machine", "in sessions 11-14", "on the Zen 1 VMs",
           "from a fresh clone at f6392ba", "commit 8979fb3 tiled", "in its slower phase",
           "the second work period", "this session's figures"]  # fmt: skip
    good = ['@pytest.fixture(scope="session")', "def pytest_sessionfinish(session):",
            '    worker = getattr(session.config, "workerinput", {})', "jax.vmap over plants",
            "at 1024 samples", "at 0.5 s", "the phases of the motion", "at facade"]  # fmt: skip
    for text in bad:
        assert any(p.search(text) for p in FORBIDDEN.values()), text
    for text in good:
        line = PYTEST_SESSION.sub("", text)
        assert not any(p.search(line) for p in FORBIDDEN.values()), text


def test_nothing_narrates_development():
    """No line of the README, the docs, the notebooks, the benchmarks or the package narrates
    how the code got here: history lives in git, user-visible changes in CHANGELOG.md,
    measurements in benchmarks/results/ and the table generated from them."""
    found = {str(p.relative_to(ROOT)): hits for p in _files() if (hits := narration(p))}
    assert not found, "narration of development:\n" + "\n".join(
        f"{path}: {hit}" for path, hits in found.items() for hit in hits
    )


def test_the_diaries_are_gone():
    assert not (ROOT / "docs" / "speed-history.md").exists()
    assert not (ROOT / "docs" / "timings.md").exists()


def test_readme_is_a_short_users_page():
    readme = ROOT / "README.md"
    assert readme.stat().st_size <= README_MAX_BYTES, f"README.md is {readme.stat().st_size} bytes"
    text = readme.read_text()
    for command in (
        'python3 -m venv .venv && .venv/bin/pip install -e ".[dev]" && .venv/bin/jaxhydro reproduce',
        ".venv/bin/python -m pytest -q -n 2",
    ):
        assert command in text, f"the quick start's command is missing: {command}"
    for verb in ("reproduce", "montecarlo", "tune", "bench"):
        assert f"`jaxhydro {verb}" in text, f"the CLI table lacks {verb}"


@pytest.mark.parametrize("page", headline.PAGES, ids=lambda p: p.name)
def test_headline_table_is_generated_from_the_results(page):
    """The table between the markers is exactly what `python -m benchmarks.headline` makes
    of the committed results (rerun it after a benchmark)."""
    assert headline.current(page.read_text()) == headline.block(), (
        f"{page.relative_to(ROOT)}: the headline table is out of date: run python -m benchmarks.headline"
    )
    assert len(headline.rows()) >= 5


def _code_cells(path):
    return [
        "".join(c["source"])
        for c in json.loads(path.read_text())["cells"]
        if c["cell_type"] == "code"
    ]


@pytest.mark.parametrize("path", sorted((ROOT / "notebooks").glob("*.ipynb")), ids=lambda p: p.name)
def test_notebooks_use_the_public_api_and_import_jaxhydro_first(path):
    """No private module (`jaxhydro._xla` and the like); `import jaxhydro` comes first, since
    it configures XLA before JAX starts."""
    cells = _code_cells(path)
    private = re.compile(r"^\s*(?:from|import)\s+jaxhydro(?:\.\w+)*\._\w+|^\s*from\s+jaxhydro(?:\.\w+)*\s+import\s+.*\b_\w+",
                         re.M)  # fmt: skip
    for src in cells:
        assert not private.search(src), (
            f"{path.name} imports a private module: {private.search(src).group(0)}"
        )
    first = [
        line for line in cells[0].splitlines() if line.strip() and not line.lstrip().startswith("#")
    ]
    assert first and first[0].startswith("import jaxhydro"), (
        f"{path.name}: the first cell must import jaxhydro first"
    )


def test_docs_site_builds_strictly(tmp_path):
    """`mkdocs build --strict`: every page of the nav exists, every `::: name` of the API
    reference resolves, and every docstring parses (Google style) without a warning."""
    missing = [m for m in ("mkdocs", "material", "mkdocstrings", "mkdocstrings_handlers.python")
               if importlib.util.find_spec(m.split(".")[0]) is None
               or (m == "mkdocstrings_handlers.python" and importlib.util.find_spec(m) is None)]  # fmt: skip
    if missing:
        pytest.skip(
            f"the docs extra is not installed ({', '.join(missing)} missing): pip install -e '.[docs]'"
        )
    proc = subprocess.run(
        [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path / "site")],
        cwd=ROOT, capture_output=True, text=True, timeout=600,
        env={**os.environ, "NO_MKDOCS_2_WARNING": "1"},
    )  # fmt: skip
    assert proc.returncode == 0, (
        f"mkdocs build --strict failed:\n{proc.stdout[-4000:]}\n{proc.stderr[-6000:]}"
    )
    assert (tmp_path / "site" / "index.html").is_file()
    assert not (ROOT / "site").exists(), "the docs must not be built into the repository"
