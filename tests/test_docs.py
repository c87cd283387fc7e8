"""The documentation's examples are real: every Python block in ``docs/`` runs, every
``vrirl`` command shown parses with the real command line, and the reference pages cover
the code.

- Each page's ```` ```python ```` blocks run in order in one namespace, in a fresh working
  directory, on one torch thread (the pages use tiny sizes).
- Each ```` ```bash ```` block's ``vrirl ...`` commands (also ``python -m vrirl``,
  ``torchrun ... -m vrirl.cli``) are parsed by ``vrirl.cli.build_parser()``; a block after
  ``<!-- docs-test: run -->`` is executed instead, in its place among the page's Python
  blocks. ``python benchmarks/<script>.py`` must name a script that exists.
- ``<!-- docs-test: requires MODULE ... -->`` skips a page whose optional extras are not
  installed; ``<!-- docs-test: skip REASON -->`` before a block leaves that block out, and
  must say why. Skips are rare: at most ``MAX_SKIPS`` in all of ``docs/``.

``mkdocs build --strict`` itself runs in CI (``.ci/run``); ``test_mkdocs_build_strict`` runs
it here too under ``-m slow`` where MkDocs is installed.
"""

from __future__ import annotations

import importlib
import importlib.util
import inspect
import re
import shlex
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import pytest
import torch

from vrirl.cli import build_parser, main

ROOT = Path(__file__).resolve().parent.parent
DOCS = ROOT / "docs"
PAGES = sorted(p for p in DOCS.rglob("*.md"))
MAX_SKIPS = 3

FENCE = re.compile(
    r"^(?P<indent>[ \t]*)```(?P<lang>[\w-]*)[^\n]*\n(?P<body>.*?)^(?P=indent)```[ \t]*$",
    re.M | re.S,
)
MARKER = re.compile(r"<!--\s*docs-test:\s*(?P<verb>\w+)(?P<arg>[^>]*?)\s*-->")
# Modules whose pages are not API pages: the command line has its generated reference,
# and the first release's re-export modules document nothing of their own.
NOT_ON_API_PAGES = {"vrirl.cli", "vrirl.continuous", "vrirl.distributed"}


@dataclass(frozen=True)
class Block:
    page: Path
    line: int
    lang: str
    code: str
    skip: str | None  # the reason, for a block marked skip
    run: bool  # a bash block marked run


def _blocks(page: Path) -> list[Block]:
    text = page.read_text()
    blocks = []
    for m in FENCE.finditer(text):
        before = text[: m.start()].rstrip()
        marker = MARKER.search(before.rsplit("\n", 1)[-1]) if before else None
        verb = marker["verb"] if marker else None
        indent = len(m["indent"])
        code = "\n".join(line[indent:] for line in m["body"].split("\n"))
        blocks.append(
            Block(
                page=page,
                line=text.count("\n", 0, m.start()) + 2,
                lang=m["lang"],
                code=code,
                skip=marker["arg"].strip() if verb == "skip" else None,
                run=verb == "run",
            )
        )
    return blocks


def _requires(page: Path) -> list[str]:
    return [
        name
        for m in MARKER.finditer(page.read_text())
        if m["verb"] == "requires"
        for name in m["arg"].split()
    ]


def _commands(script: str) -> list[list[str]]:
    """The simple commands of a shell script, as argument lists (comments dropped)."""
    commands = []
    for line in script.replace("\\\n", " ").split("\n"):
        lexer = shlex.shlex(line, posix=True, punctuation_chars=True)
        lexer.whitespace_split = True
        current: list[str] = []
        for token in lexer:
            if token and set(token) <= set("();<>|&"):
                commands.append(current)
                current = []
            else:
                current.append(token)
        commands.append(current)
    return [c for c in commands if c]


def _vrirl_argv(command: list[str]) -> list[str] | None:
    """The ``vrirl`` arguments of a command that runs vrirl's CLI, else None."""
    while command and re.fullmatch(r"\w+=.*", command[0]):
        command = command[1:]  # VAR=value prefixes
    if not command:
        return None
    if command[0] == "vrirl":
        return command[1:]
    if command[0] in ("python", "python3", "torchrun"):
        for i in range(1, len(command) - 1):
            if command[i] == "-m" and command[i + 1] in ("vrirl", "vrirl.cli"):
                return command[i + 2 :]
    return None


def _page_id(page: Path) -> str:
    return page.relative_to(DOCS).as_posix()


def _runnable(page: Path) -> bool:
    return any(b.skip is None and (b.lang == "python" or b.run) for b in _blocks(page))


@pytest.mark.parametrize("page", [p for p in PAGES if _runnable(p)], ids=_page_id)
def test_the_pages_examples_run(page, tmp_path, monkeypatch):
    for module in _requires(page):
        pytest.importorskip(module, reason=f"{_page_id(page)} needs {module}")
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("MPLBACKEND", "Agg")
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    namespace: dict = {"__name__": "docs_example"}
    try:
        for block in _blocks(page):
            where = f"{_page_id(page)}:{block.line}"
            if block.skip is not None:
                continue
            if block.lang == "python":
                exec(compile(block.code, where, "exec"), namespace)
            elif block.run:
                for command in _commands(block.code):
                    argv = _vrirl_argv(command)
                    assert argv is not None, f"{where}: a run block holds only vrirl commands"
                    assert main(argv) == 0, f"{where}: vrirl {shlex.join(argv)} failed"
    finally:
        torch.set_num_threads(threads)


def _shell_blocks() -> list[Block]:
    return [b for p in PAGES for b in _blocks(p) if b.lang in ("bash", "sh", "shell")]


@pytest.mark.parametrize("block", _shell_blocks(), ids=lambda b: f"{_page_id(b.page)}:{b.line}")
def test_the_shell_commands_parse(block):
    where = f"{_page_id(block.page)}:{block.line}"
    for command in _commands(block.code):
        if command[0] in ("python", "python3") and command[1:2] and command[1].endswith(".py"):
            assert (ROOT / command[1]).is_file(), f"{where}: no script {command[1]}"
        argv = _vrirl_argv(command)
        if argv is None:
            continue
        try:
            build_parser().parse_args(argv)
        except SystemExit as exc:
            help_asked = exc.code == 0 and ({"-h", "--help"} & set(argv))
            assert help_asked, f"{where}: vrirl {shlex.join(argv)} does not parse"


def test_the_docs_have_examples_and_commands():
    """The extraction finds what the pages hold (a broken fence pattern finds nothing)."""
    blocks = [b for p in PAGES for b in _blocks(p)]
    python = [b for b in blocks if b.lang == "python"]
    commands = [c for b in _shell_blocks() for c in _commands(b.code) if _vrirl_argv(c)]
    assert len(python) >= 8 and len(commands) >= 10, (len(python), len(commands))
    for page in ("index.md", "tutorials/paper-grid.md", "tutorials/your-mdp.md"):
        assert any(b.page == DOCS / page for b in python), f"{page} has no Python example"


def test_skips_are_rare_and_justified():
    skips = [b for p in PAGES for b in _blocks(p) if b.skip is not None]
    assert len(skips) <= MAX_SKIPS, [f"{_page_id(b.page)}:{b.line}" for b in skips]
    for b in skips:
        assert len(b.skip) >= 10, f"{_page_id(b.page)}:{b.line}: a skip says why"
    markers = [m["verb"] for p in PAGES for m in MARKER.finditer(p.read_text())]
    assert set(markers) <= {"skip", "run", "requires"}, markers


def _public_modules() -> list[str]:
    names = []
    for path in sorted((ROOT / "src" / "vrirl").rglob("*.py")):
        parts = path.relative_to(ROOT / "src").with_suffix("").parts
        if parts[-1] == "__init__":
            parts = parts[:-1]
        if any(p.startswith("_") for p in parts):  # private modules, __main__
            continue
        name = ".".join(parts)
        if name in NOT_ON_API_PAGES or name.startswith("vrirl.cli."):
            continue
        names.append(name)
    return names


def test_every_public_module_is_on_an_api_page():
    directive = re.compile(r"^::: ([\w.]+)", re.M)
    pages = (DOCS / "api").glob("*.md")
    documented = {m[1] for p in pages for m in directive.finditer(p.read_text())}
    missing = [m for m in _public_modules() if m not in documented]
    assert not missing, (
        f"modules on no API page: {missing}; add a '::: <module>' line to the page of its "
        "area under docs/api/ (see docs/api/index.md)"
    )
    stale = sorted(documented - set(_public_modules()))
    assert not stale, f"docs/api/ names modules that do not exist: {stale}"


def test_the_core_page_lists_every_top_level_name():
    """docs/api/core.md's table is the map of ``import vrirl``: every name in
    ``vrirl.__all__`` is in it, and it names nothing the package does not export."""
    import vrirl

    text = (DOCS / "api" / "core.md").read_text()
    table = "\n".join(line for line in text.splitlines() if line.startswith("| `"))
    listed = set(re.findall(r"`(\w+)`", table))
    missing = [name for name in vrirl.__all__ if name not in listed]
    assert not missing, f"names vrirl exports that docs/api/core.md does not list: {missing}"
    # Besides the exports, the table may name what a listed subpackage holds (envs's).
    stale = [n for n in listed - set(vrirl.__all__) if not hasattr(vrirl.envs, n)]
    assert not stale, f"docs/api/core.md lists names vrirl does not export: {stale}"


def _cli_reference():
    path = DOCS / "hooks" / "cli_reference.py"
    spec = importlib.util.spec_from_file_location("cli_reference", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_the_cli_reference_lists_every_subcommand_and_option():
    hook = _cli_reference()
    text = hook.reference_markdown()
    commands = list(hook.subcommands(build_parser()))
    assert {"vrirl grid", "vrirl fit", "vrirl jigsaws synth"} <= {name for name, _, _ in commands}
    for name, parser, _ in commands:
        heading = re.search(rf"^#+ `{re.escape(name)}`$", text, re.M)
        assert heading, f"no section for {name}"
        section = text[heading.end() :].split("\n#", 1)[0]
        for action in parser._actions:
            for option in action.option_strings:
                if option not in ("-h", "--help"):
                    assert f"`{option}`" in section, f"{name}: {option} missing"
    assert (DOCS / "cli.md").read_text().count(hook.MARKER) == 1


@pytest.mark.slow
def test_mkdocs_build_strict(tmp_path):
    pytest.importorskip("mkdocs", reason="the docs extra is not installed")
    pytest.importorskip("mkdocstrings", reason="the docs extra is not installed")
    cmd = [sys.executable, "-m", "mkdocs", "build", "--strict", "--site-dir", str(tmp_path)]
    done = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert done.returncode == 0, done.stderr[-3000:]
    assert (tmp_path / "cli" / "index.html").is_file()


def _documented_objects():
    """Every public function, class and method of the API pages' modules, by name."""
    for name in _public_modules():
        try:
            module = importlib.import_module(name)
        except ImportError:  # a module of an optional extra not installed (mce_peer: peers)
            continue
        for attr in getattr(module, "__all__", []):
            obj = getattr(module, attr, None)
            if inspect.isfunction(obj) or inspect.isclass(obj):
                yield f"{name}.{attr}", obj
            if inspect.isclass(obj):
                for meth, fn in vars(obj).items():
                    if inspect.isfunction(fn) and not meth.startswith("_"):
                        yield f"{name}.{attr}.{meth}", fn


def test_every_docstrings_sections_start_a_line():
    """A docstring whose body is indented unevenly keeps its 'Args:' indented once
    dedented, and the site renders the arguments as one run-on paragraph with no table
    (fit_rl's did: its body sat three columns right of one line's)."""
    section = re.compile(r"^[ \t]+(Args|Returns|Raises|Yields|Attributes|Examples?):\s*$", re.M)
    bad = sorted(
        {n for n, obj in _documented_objects() if section.search(inspect.getdoc(obj) or "")}
    )
    assert not bad, f"docstring sections indented after dedenting: {bad}"


_BENCH_SCRIPTS = [p for p in sorted((ROOT / "benchmarks").glob("*.py")) if p.name != "workloads.py"]


@pytest.mark.parametrize("script", _BENCH_SCRIPTS, ids=lambda p: p.name)  # workloads: a module
def test_every_benchmarks_help_prints(script):
    """``python benchmarks/optimizers.py --help`` raised argparse's format error: a bare
    ``%`` in a help string."""
    out = subprocess.run(
        [sys.executable, str(script), "--help"], capture_output=True, text=True, timeout=120
    )
    assert out.returncode == 0, out.stderr[-500:]
    assert "usage:" in out.stdout
