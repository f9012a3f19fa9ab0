"""The documentation's code blocks, run as written, and the README's length.

The rule (docs/index.md, "The code blocks"): every shell and Python block of README.md and
docs/**/*.md carries a title. A block titled ``runs as written`` is run here exactly as it
stands; every Python block is one. A shell block titled ``example: …`` shows a command to adapt
or one that takes hours, and is not run. Each page's blocks run in their order on the page, its
Python blocks in one namespace, in a fresh temporary folder per page that holds copies of the
repository's ``datasets/*.toml`` recipes and ``flights/``, with ``ZOO_CACHE`` a temporary folder
so that shipped models are pulled by name from ``pretrained/``, offline. A block named in
``SLOW``, and every block after it on its page, runs in the slow tier.
"""

import os
import re
import shutil
import subprocess
import sys
import traceback
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
README = ROOT / "README.md"
PAGES = [README, *sorted((ROOT / "docs").rglob("*.md"))]
README_LINES = 250
RUNS = "runs as written"
EXAMPLE = "example"
PYTHON = {"python", "py"}
SHELL = {"sh", "bash", "shell", "console"}

SLOW = {
    # page: a piece of each block that takes more than about ten seconds on two cores
    "docs/deployment.md": ["zoo bench gmm.trn-loop"],
    "docs/estimators.md": ["--estimator gsf"],
    "docs/evaluation.md": ["zoo eval gmm.trn-loop fixed-gaussian.trn-loop --data trn-tiny"],
    "docs/your-own-map.md": ["zoo eval gmm.trn-loop fixed-gaussian.trn-loop"],
}

FENCE = re.compile(r"^(?P<indent> *)(?P<fence>`{3,}|~{3,})\s*(?P<info>.*)$")
TITLE = re.compile(r'title="(?P<title>[^"]*)"')


@dataclass(frozen=True)
class Block:
    page: str
    line: int
    language: str
    title: str | None
    code: str

    @property
    def name(self) -> str:
        return f"{self.page}:{self.line}"


def read_blocks(path: Path) -> list[Block]:
    r"""The fenced code blocks of a Markdown file, each with the line of its opening fence."""
    page = path.relative_to(ROOT).as_posix()
    found = []
    lines = path.read_text().splitlines()
    index = 0
    while index < len(lines):
        opening = FENCE.match(lines[index])
        if not opening:
            index += 1
            continue
        indent, fence, info = opening["indent"], opening["fence"], opening["info"]
        start = index
        body = []
        index += 1
        while index < len(lines):
            closing = lines[index].strip()
            if closing.startswith(fence) and set(closing) == {fence[0]}:
                break
            body.append(lines[index][len(indent) :] if lines[index].startswith(indent) else "")
            index += 1
        index += 1
        title = TITLE.search(info)
        language = info.split()[0].lower() if info.split() else ""
        code = "\n".join(body) + "\n"
        found.append(Block(page, start + 1, language, title and title["title"], code))
    return found


BLOCKS = [block for path in PAGES for block in read_blocks(path)]
RUNNABLE = [block for block in BLOCKS if block.title == RUNS]


def page_blocks(page: str) -> list[Block]:
    return [block for block in RUNNABLE if block.page == page]


def is_slow(block: Block) -> bool:
    r"""A block named in ``SLOW``, or one after such a block on its page."""
    pieces = SLOW.get(block.page, [])
    for earlier in page_blocks(block.page):
        if any(piece in earlier.code for piece in pieces):
            return True
        if earlier == block:
            return False
    return False


def _params() -> list:
    params = []
    for block in RUNNABLE:
        marks = [pytest.mark.xdist_group(block.page)]
        if is_slow(block):
            marks.append(pytest.mark.slow)
        params.append(pytest.param(block, id=block.name, marks=marks))
    return params


@dataclass
class PageRun:
    folder: Path
    cache: Path
    namespace: dict = field(default_factory=lambda: {"__name__": "__main__"})
    outcomes: dict[int, str | None] = field(default_factory=dict)


RUNS_BY_PAGE: dict[str, PageRun] = {}


@pytest.fixture(scope="session")
def docs_root(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("docs")


def page_run(page: str, root: Path) -> PageRun:
    if page not in RUNS_BY_PAGE:
        slug = re.sub(r"[^A-Za-z0-9]+", "-", page).strip("-")
        folder = root / slug / "work"
        (folder / "datasets").mkdir(parents=True)
        for recipe in sorted((ROOT / "datasets").glob("*.toml")):
            shutil.copy(recipe, folder / "datasets" / recipe.name)
        no_images = shutil.ignore_patterns("*.npy")
        shutil.copytree(ROOT / "flights", folder / "flights", ignore=no_images)
        RUNS_BY_PAGE[page] = PageRun(folder=folder, cache=root / slug / "cache")
    return RUNS_BY_PAGE[page]


def page_environment(run: PageRun) -> dict[str, str]:
    environment = dict(os.environ)
    environment.pop("ZOO_REGISTRY", None)
    binaries = str(Path(sys.executable).parent)
    environment["PATH"] = binaries + os.pathsep + environment.get("PATH", "")
    environment["ZOO_CACHE"] = str(run.cache)
    environment["MPLBACKEND"] = "Agg"
    return environment


@contextmanager
def inside(run: PageRun):
    r"""The page's folder as the current one and its environment, restored afterwards."""
    saved_folder, saved_environment = Path.cwd(), dict(os.environ)
    os.chdir(run.folder)
    os.environ.clear()
    os.environ.update(page_environment(run))
    try:
        yield
    finally:
        os.chdir(saved_folder)
        os.environ.clear()
        os.environ.update(saved_environment)


def execute(run: PageRun, block: Block) -> str | None:
    r"""Runs one block; returns ``None``, or what went wrong in a few lines."""
    if block.language in PYTHON:
        # Blank lines first, so that a traceback gives the line numbers of the Markdown file.
        code = compile("\n" * block.line + block.code, str(ROOT / block.page), "exec")
        with inside(run):
            try:
                exec(code, run.namespace)
            except Exception:  # the block's failure, reported with its traceback
                return traceback.format_exc()[-3000:]
        return None
    if block.language in SHELL:
        result = subprocess.run(
            ["bash", "-e", "-o", "pipefail", "-c", block.code],
            cwd=run.folder,
            env=page_environment(run),
            capture_output=True,
            text=True,
            timeout=900,
        )
        if result.returncode != 0:
            tail = (result.stdout[-2000:] + "\n" + result.stderr[-3000:]).strip()
            return f"exit code {result.returncode}\n{tail}"
        return None
    return f"a {block.language or 'plain'} block cannot be titled {RUNS!r}: only shell or Python"


@pytest.fixture
def page(request: pytest.FixtureRequest, docs_root: Path) -> PageRun:
    r"""The block's page with its earlier blocks run: set-up, not the block's own time."""
    block = request.node.callspec.params["block"]
    run = page_run(block.page, docs_root)
    for earlier in page_blocks(block.page):
        if earlier == block:
            break
        if earlier.line not in run.outcomes:
            run.outcomes[earlier.line] = execute(run, earlier)
        if run.outcomes[earlier.line] is not None:
            pytest.fail(f"{earlier.name}, an earlier block of this page, failed", pytrace=False)
    return run


@pytest.mark.parametrize("block", _params())
def test_block_runs_as_written(block: Block, page: PageRun):
    if block.line not in page.outcomes:
        page.outcomes[block.line] = execute(page, block)
    if page.outcomes[block.line] is not None:
        pytest.fail(f"{block.name} does not run as written: {page.outcomes[block.line]}")


def test_every_block_says_what_it_is():
    wrong = []
    for block in BLOCKS:
        if block.language in PYTHON and block.title != RUNS:
            wrong.append(f"{block.name}: a Python block is titled {RUNS!r}, and runs")
        elif block.language in SHELL and block.title != RUNS:
            if not (block.title or "").startswith(EXAMPLE):
                wrong.append(f"{block.name}: a shell block is titled {RUNS!r} or 'example: …'")
    assert not wrong, "\n".join(wrong)


def test_the_docs_have_runnable_blocks():
    assert len(RUNNABLE) >= 10
    assert any(block.page == "README.md" for block in RUNNABLE)


def test_readme_is_short():
    lines = len(README.read_text().splitlines())
    if lines > README_LINES:
        pytest.fail(
            f"README.md has {lines} lines, more than {README_LINES}: move text to docs/",
            pytrace=False,
        )


def test_readme_links_resolve():
    text = README.read_text()
    missing = []
    for target in re.findall(r"\]\(([^)\s]+)\)", text):
        if re.match(r"[a-z]+://", target) or target.startswith("#"):
            continue
        if not (ROOT / target.split("#")[0]).exists():
            missing.append(target)
    assert not missing, f"README.md links to missing files: {missing}"
