"""The documentation stays true to the repository (pure text: no JAX, no arj import; well under a second).

1. Every file that a docstring or comment of ``arj/**/*.py``, ``benchmarks/*.py`` or ``tests/*.py`` cites by
   path exists in the repository, and none cites a path outside it (``../...``, an absolute path, the thesis'
   text file): the design is ``docs/design.md``, the thesis is cited by title and chapter.
2. ``README.md`` is an overview of at most 260 lines that holds the two fresh-machine commands verbatim, the
   second exactly as ``.ci/run`` runs it.
3. Every relative link in ``README.md`` and ``docs/*.md`` points at an existing file (and, with ``#anchor``, at
   an existing heading of a markdown file).

Each checker is also run on crafted input that it must reject, so none of them passes vacuously.
"""
from __future__ import annotations

import ast
import io
import re
import tokenize
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]

# The README's two commands for a fresh machine (Python 3.11+, no GPU).
MAIN_JOB = "python3 -m venv .venv && . .venv/bin/activate && pip install -e '.[plot]' && arj demo"
TEST_SUITE = "pip install -q -e '.[dev]' && python -m pytest -q -n 2 --dist loadfile"
README_MAX_LINES = 260

# ---------------------------------------------------------------------------------------------------------
# 1. Path citations in docstrings and comments

_EXT = r"(?:md|toml|py|ipynb|sh|txt|json|cfg|yaml|yml)"
# Text is cut into words of path characters; a word is a citation when it is a path with at least one folder
# (optionally led by ../ or /) and a known suffix, or a bare upper-case markdown file at the root (README.md).
# Placeholders such as ``configs/<study>.toml`` are cut at ``<`` and never match.
_WORD_RE = re.compile(r"[\w./-]+")
_PATH_RE = re.compile(rf"(?:\.\./|/)?(?:[\w.-]+/)+[\w.-]+\.{_EXT}|[A-Z][A-Z_]*\.md")
_OUTSIDE_RE = re.compile(r"\.\./shared|(?<![\w.])shared/thesis|thesis\.txt|/work/")


def _top_level() -> set[str]:
    return {p.name for p in REPO.iterdir()}


def path_problems(text: str, where: str, top_level: set[str] | None = None) -> list[str]:
    """Problems with the path citations in ``text`` (a docstring or comment found at ``where``)."""
    top = _top_level() if top_level is None else top_level
    problems = []
    for m in _OUTSIDE_RE.finditer(text):
        problems.append(f"{where}: cites {m.group(0)!r}, outside the repository "
                        "(the thesis is cited by title and chapter, the design is docs/design.md)")
    for m in _WORD_RE.finditer(text):
        cited = m.group(0).rstrip(".")
        if not _PATH_RE.fullmatch(cited):
            continue
        if cited.startswith(("../", "/")):
            inner = re.sub(r"^(\.\./)+", "", cited)
            # a ``../`` path relative to one of the repository's folders (a sweep spec's ``base``) is fine
            if not (cited.startswith("../") and inner.split("/")[0] in top and (REPO / inner).exists()) \
                    and not _OUTSIDE_RE.search(cited):
                problems.append(f"{where}: cites {cited!r}, a path outside the repository")
            continue
        parts = cited.split("/")
        if len(parts) == 1:  # a bare upper-case markdown file: it must be at the repository root
            if not (REPO / cited).is_file():
                problems.append(f"{where}: cites {cited!r}, which is not a file of the repository")
            continue
        if parts[0] not in top:
            continue  # another project's path (e.g. a MuJoCo source file), not a claim about this repository
        if re.fullmatch(r"[A-Z]+", Path(parts[-1]).stem):
            continue  # a command-line placeholder: benchmarks/NAME.py, configs/STUDY.toml
        if not (REPO / cited).exists():
            problems.append(f"{where}: cites {cited!r}, which does not exist in the repository")
    return problems


def docs_and_comments(source: str, name: str) -> list[tuple[str, str]]:
    """(where, text) of every docstring, bare string statement and comment of a Python source, one entry per
    line of text (``where`` = file:line, counted from the string's first line)."""
    out = []
    tree = ast.parse(source, filename=name)
    for node in ast.walk(tree):
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
            for k, line in enumerate(node.value.value.splitlines()):
                out.append((f"{name}:{node.lineno + k}", line))
    for tok in tokenize.generate_tokens(io.StringIO(source).readline):
        if tok.type == tokenize.COMMENT:
            out.append((f"{name}:{tok.start[0]}", tok.string))
    return out


def file_problems(source: str, name: str, top_level: set[str] | None = None) -> list[str]:
    """Citation problems of one Python source. Fast path: the raw text is checked first (one regex pass) and
    only a file with a suspect path is parsed to keep the suspects that lie in docstrings or comments."""
    if not path_problems(source, name, top_level):
        return []
    problems = []
    for where, text in docs_and_comments(source, name):
        problems += path_problems(text, where, top_level)
    return problems


def _python_files() -> list[Path]:
    files = sorted((REPO / "arj").rglob("*.py")) + sorted((REPO / "benchmarks").glob("*.py"))
    return files + sorted((REPO / "tests").glob("*.py"))


def test_docstrings_cite_only_files_of_the_repository():
    problems = []
    top = _top_level()
    files = _python_files()
    assert len(files) > 30, files  # the walk found the sources
    for f in files:
        problems += file_problems(f.read_text(encoding="utf-8"), f.relative_to(REPO).as_posix(), top)
    assert not problems, "\n".join(problems)


def test_path_checker_rejects_bad_citations():
    crafted = (
        '"""Conventions (DESIGN.md); see docs/no_such_page.md and configs/no_such_study.toml."""\n'
        "def f():\n"
        '    """After the thesis in ../shared/thesis.txt; tests/test_no_such_file.py checks it."""\n'
        "    return 1  # benchmarks/no_such_bench.py; /tmp/elsewhere/x.py; ../../elsewhere/notes.md\n"
    )
    found = []
    for where, text in docs_and_comments(crafted, "crafted.py"):
        found += path_problems(text, where, {"docs", "configs", "tests", "benchmarks", "arj"})
    joined = "\n".join(found)
    for bad in ("'DESIGN.md'", "docs/no_such_page.md", "configs/no_such_study.toml", "../shared",
                "tests/test_no_such_file.py", "benchmarks/no_such_bench.py", "/tmp/elsewhere/x.py",
                "../../elsewhere/notes.md"):
        assert bad in joined, (bad, joined)
    assert len(file_problems(crafted, "crafted.py", {"docs", "configs", "tests", "benchmarks", "arj"})) == len(found)
    # a path in code (not a docstring or comment) is not a citation
    assert file_problems('x = "docs/no_such_page.md"\n', "code.py", {"docs"}) == []
    # ... while real files, other projects' paths, placeholders and dotted module names pass
    fine = ("docs/design.md, configs/uq1d.toml, tests/test_docs.py, benchmarks/sweep.py, arj/sim/camera.py, "
            "README.md, mujoco/src/engine/engine_ray.c, benchmarks/NAME.py, configs/<study>.toml, arj.sim.camera, "
            'base = "../configs/uq1d.toml"')
    assert path_problems(fine, "fine", _top_level()) == []


# ---------------------------------------------------------------------------------------------------------
# 2. README: short, with the two commands


def ci_test_command() -> str:
    """The command ``.ci/run`` runs after its ``# README test command`` marker."""
    lines = (REPO / ".ci" / "run").read_text(encoding="utf-8").splitlines()
    for i, line in enumerate(lines):
        if line.strip().startswith("# README test command"):
            return next(x.strip() for x in lines[i + 1:] if x.strip())
    raise AssertionError(".ci/run has no '# README test command' marker")


def readme_problems(text: str, ci_command: str) -> list[str]:
    problems = []
    n = len(text.splitlines())
    if n > README_MAX_LINES:
        problems.append(f"README.md has {n} lines, expected at most {README_MAX_LINES} (move detail to docs/)")
    code_lines = {line.strip() for block in re.findall(r"```[^\n]*\n(.*?)```", text, re.S)
                  for line in block.splitlines()}
    for cmd in (MAIN_JOB, TEST_SUITE, ci_command):
        if cmd not in code_lines:
            problems.append(f"README.md lacks the command line {cmd!r} in a code block")
    return problems


def test_readme_is_short_and_holds_the_two_commands():
    ci = ci_test_command()
    assert ci == TEST_SUITE, f".ci/run runs {ci!r}, the README's test command is {TEST_SUITE!r}"
    problems = readme_problems((REPO / "README.md").read_text(encoding="utf-8"), ci)
    assert not problems, "\n".join(problems)


def test_readme_checker_rejects_a_long_readme_or_a_changed_command():
    good = f"# arj\n\n```bash\n{MAIN_JOB}\n```\n\n```bash\n{TEST_SUITE}\n```\n"
    assert readme_problems(good, TEST_SUITE) == []
    assert readme_problems(good + "x\n" * README_MAX_LINES, TEST_SUITE)
    assert readme_problems(good.replace("-n 2", "-n 4"), TEST_SUITE)
    assert readme_problems(good.replace("```bash\n" + MAIN_JOB, MAIN_JOB + "\n```bash\n"), TEST_SUITE)


# ---------------------------------------------------------------------------------------------------------
# 3. Relative links in README.md and docs/*.md

_LINK_RE = re.compile(r"!?\[[^\]]*\]\(\s*<?([^)\s>]+)>?(?:\s+\"[^\"]*\")?\s*\)")


def heading_anchors(markdown: str) -> set[str]:
    """GitHub's anchors of a markdown file's headings (outside code blocks)."""
    anchors, seen = set(), {}
    text = re.sub(r"```.*?```", "", markdown, flags=re.S)
    for m in re.finditer(r"^#{1,6}\s+(.+?)\s*#*\s*$", text, re.M):
        slug = re.sub(r"[^\w\- ]", "", m.group(1).strip().lower()).replace(" ", "-")
        k = seen.get(slug, 0)
        seen[slug] = k + 1
        anchors.add(slug if k == 0 else f"{slug}-{k}")
    return anchors


def link_problems(md_path: Path, text: str) -> list[str]:
    problems = []
    stripped = re.sub(r"```.*?```", "", text, flags=re.S)
    for m in _LINK_RE.finditer(stripped):
        target = m.group(1)
        if re.match(r"^[a-z][a-z0-9+.-]*:", target, re.I):  # http:, https:, mailto:
            continue
        file_part, _, anchor = target.partition("#")
        dest = (md_path.parent / file_part).resolve() if file_part else md_path.resolve()
        where = f"{md_path.name}: link {target!r}"
        if not file_part:  # an anchor of this page
            if anchor not in heading_anchors(text):
                problems.append(f"{where}: no heading with anchor #{anchor} on this page")
        elif REPO not in dest.parents and dest != REPO:
            problems.append(f"{where} leaves the repository")
        elif not dest.exists():
            problems.append(f"{where} points at a missing file")
        elif anchor and dest.suffix == ".md":
            if anchor not in heading_anchors(dest.read_text(encoding="utf-8")):
                problems.append(f"{where}: no heading with anchor #{anchor} in {dest.name}")
    return problems


def _markdown_files() -> list[Path]:
    return [REPO / "README.md"] + sorted((REPO / "docs").glob("*.md"))


def test_markdown_links_point_at_existing_files():
    files = _markdown_files()
    assert (REPO / "docs" / "design.md") in files
    problems = []
    for f in files:
        problems += link_problems(f, f.read_text(encoding="utf-8"))
    assert not problems, "\n".join(problems)


def test_link_checker_rejects_broken_links():
    md = REPO / "docs" / "crafted.md"  # never written: only its folder matters
    text = ("# Crafted page\n\n## A heading\n\n[ok](design.md) [ok](#a-heading) [ok](https://example.org/x.md) "
            "[ok](../README.md)\n")
    assert link_problems(md, text) == []
    for bad in ("[x](no_such_page.md)", "![x](img/no_such.png)", "[x](design.md#no-such-heading)",
                "[x](#no-such-heading)", "[x](../../outside.md)"):
        assert link_problems(md, text + bad + "\n"), bad
