"""The README and docs/: links that resolve, no commit hash, no path outside the repository, a
README within 300 lines whose first code block runs as written."""

from __future__ import annotations

import re
import shlex
import shutil
import subprocess
from pathlib import Path

import pytest

from hil.cli import build_parser

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
PAGES = [README, *DOCS]
README_MAX_LINES = 300
#: Source text whose comments and docstrings must not name what the documents must not either.
SOURCE_SUFFIXES = {".py", ".sh", ".c", ".yaml", ".dbc", ""}
SOURCES = sorted(p for d in ("hil", "firmware_sim", "benchmarks", "tests", ".ci")
                 for p in (ROOT / d).rglob("*")
                 if p.is_file() and p.suffix in SOURCE_SUFFIXES and "__pycache__" not in p.parts)
#: A path outside the repository: the parent of its root, or an absolute path of this machine's
#: work areas. (System interfaces such as /proc/PID/stat or /dev/null name no file of a machine.)
OUTSIDE = re.compile(r"(?:^|[\s`'\"(])\.\./|/work/|/home/|\bDESIGN\.md|/Users/")
HEX = re.compile(r"(?<![0-9A-Za-z_./#-])[0-9a-f]{7,40}(?![0-9A-Za-z_])")
LINK = re.compile(r"(?<!!)\[[^\]]*\]\(([^)\s]+)\)")
FENCE = re.compile(r"^```[^\n]*\n(.*?)^```", re.M | re.S)


def text(path: Path) -> str:
    return path.read_text(encoding="utf-8")


def prose(path: Path) -> str:
    """The text of a page outside its code blocks (where a link is a link)."""
    return FENCE.sub("", text(path))


def slug(heading: str) -> str:
    """GitHub's anchor of a heading: lower case, punctuation but '-' and '_' dropped, spaces to '-'."""
    s = heading.strip().lower()
    s = re.sub(r"[^\w\- ]", "", s)
    return s.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    seen: dict[str, int] = {}
    out = set()
    for line in prose(path).splitlines():
        m = re.match(r"^#{1,6} (.+)$", line)
        if not m:
            continue
        base = slug(m.group(1))
        n = seen.get(base, 0)
        seen[base] = n + 1
        out.add(base if n == 0 else f"{base}-{n}")
    return out


@pytest.mark.parametrize("page", PAGES, ids=lambda p: p.relative_to(ROOT).as_posix())
def test_every_relative_link_points_at_a_file_and_anchor_that_exist(page):
    broken = []
    for target in LINK.findall(prose(page)):
        if re.match(r"^[a-z][a-z0-9+.-]*:", target):        # http:, https:, mailto:
            continue
        file, _, anchor = target.partition("#")
        dest = (page.parent / file).resolve() if file else page
        if ROOT not in dest.parents and dest != ROOT:
            broken.append(f"{target}: outside the repository")
        elif not dest.exists():
            broken.append(f"{target}: no such file")
        elif anchor and (dest.suffix != ".md" or anchor not in anchors(dest)):
            broken.append(f"{target}: no heading #{anchor} in {dest.relative_to(ROOT)}")
    assert not broken, f"{page.relative_to(ROOT)}: " + "; ".join(broken)


def test_the_slug_is_github_s():
    assert slug("Faults on the full bench: `hil run --faults FILE`") == \
        "faults-on-the-full-bench-hil-run---faults-file"
    assert slug("Table 2 — `hil simulate --bands`") == "table-2--hil-simulate---bands"


def test_a_broken_link_is_found(tmp_path):
    page = tmp_path / "p.md"
    page.write_text("# Top\n[a](#top) [b](#nowhere)\n", encoding="utf-8")
    assert "top" in anchors(page) and "nowhere" not in anchors(page)


def _commits(candidates: set[str]) -> set[str]:
    """The candidates that name a commit of this repository (short or full hash)."""
    if not candidates:
        return set()
    query = "".join(f"{c}^{{commit}}\n" for c in sorted(candidates))
    out = subprocess.run(["git", "-C", str(ROOT), "cat-file", "--batch-check"], input=query,
                         capture_output=True, text=True, check=True).stdout.splitlines()
    return {c for c, line in zip(sorted(candidates), out, strict=True)
            if not line.endswith(("missing", "ambiguous"))}


@pytest.mark.skipif(shutil.which("git") is None or not (ROOT / ".git").exists(),
                    reason="not a git checkout: no commits to compare the text with")
def test_no_text_names_a_commit_of_this_repository():
    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "HEAD"], capture_output=True,
                          text=True, check=True).stdout.strip()
    assert _commits({head[:7]}) == {head[:7]}                   # the check itself can find one
    named = {}
    for path in PAGES + SOURCES:
        for h in _commits(set(HEX.findall(text(path)))):
            named.setdefault(path.relative_to(ROOT).as_posix(), []).append(h)
    assert not named, f"commit hashes named: {named}"


def test_no_text_names_a_path_outside_the_repository():
    found = [f"{p.relative_to(ROOT)}:{n}: {line.strip()}"
             for p in PAGES + SOURCES if p != Path(__file__)
             for n, line in enumerate(text(p).splitlines(), 1) if OUTSIDE.search(line)]
    assert not found, "\n".join(found)
    assert OUTSIDE.search("see ../shared/DESIGN.md") and OUTSIDE.search("/work/shared/tools/x")
    assert not OUTSIDE.search("cpu per tick from /proc/PID/stat")


def test_readme_is_at_most_300_lines():
    assert len(text(README).splitlines()) <= README_MAX_LINES


def first_block() -> list[str]:
    block = FENCE.search(text(README))
    assert block, "the README has no code block"
    lines = [line.split(" #")[0].strip() for line in block.group(1).splitlines()]
    return [line for line in lines if line and not line.startswith("#")]


def test_the_first_block_sets_up_runs_the_bench_and_runs_ci_s_test_command():
    commands = [c.strip() for line in first_block() for c in line.split("&&")]
    assert commands[0] == "python3 -m venv .venv"
    assert any(c.startswith(".venv/bin/hil run") for c in commands)
    ci = text(ROOT / ".ci" / "run").splitlines()
    test_command = ".venv/bin/python -m pytest -q -rs"
    assert test_command in commands
    assert test_command in [line.strip() for line in ci], ".ci/run must run the README's test command"


def test_every_command_of_the_first_block_is_runnable(capsys):
    """Each one as far as it goes without running the bench: the venv module, the extra pip
    installs, the `hil` sub-command's options (parsed, and its --help), pytest's options."""
    tomllib = pytest.importorskip("tomllib", reason="tomllib is Python 3.11's: pyproject unread")
    meta = tomllib.loads(text(ROOT / "pyproject.toml"))
    checked = 0
    for command in (c.strip() for line in first_block() for c in line.split("&&")):
        argv = shlex.split(command)
        prog = Path(argv[0]).name
        if prog.startswith("python") and argv[1:3] == ["-m", "venv"]:
            import venv  # noqa: F401 - the module the command runs
        elif prog == "pip":
            assert argv[1:3] == ["install", "-e"]
            extras = re.fullmatch(r"\.(?:\[(.+)\])?", argv[3])
            assert extras, argv
            for extra in (extras.group(1) or "").split(","):
                assert not extra or extra in meta["project"]["optional-dependencies"], extra
        elif prog == "hil":
            assert meta["project"]["scripts"]["hil"] == "hil.cli:main"
            args = build_parser(argv[1]).parse_args(argv[1:])
            assert args.command == argv[1]
            with pytest.raises(SystemExit) as exit_:
                build_parser(argv[1]).parse_args([*argv[1:], "--help"])
            assert exit_.value.code == 0
        elif prog.startswith("python") and argv[1:3] == ["-m", "pytest"]:
            assert pytest.main([*argv[3:], "--help"]) == pytest.ExitCode.OK   # parses them, runs none
        else:
            pytest.fail(f"the README's first block names a command this test cannot check: {command}")
        checked += 1
    capsys.readouterr()
    assert checked >= 4


def test_every_hil_command_in_the_readme_parses():
    """Every `hil ...` line of the README's shell blocks names options the command has."""
    bad = []
    for block in FENCE.finditer(text(README)):
        if not text(README)[block.start():].startswith("```bash"):
            continue
        for line in block.group(1).splitlines():
            line = line.split(" #")[0].strip().rstrip("&").strip()
            if not line.startswith(("hil ", ".venv/bin/hil ")):
                continue
            argv = shlex.split(line)[1:]
            try:
                build_parser(argv[0]).parse_args(argv)
            except SystemExit:
                bad.append(line)
    assert not bad, bad


def test_every_chapter_is_linked_from_the_readme():
    linked = {(README.parent / t.partition("#")[0]).resolve() for t in LINK.findall(prose(README))}
    missing = [d.name for d in DOCS if d.resolve() not in linked]
    assert not missing, (f"docs/{missing[0]} is linked from nowhere in the README: add it to the "
                         f"README's 'Chapters:' line, e.g. [name](docs/{missing[0]})")
