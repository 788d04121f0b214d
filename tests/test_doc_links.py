"""Every pointer of the docs leads somewhere: links, repository paths, module names, decisions and anchors resolve.

Checked in README.md and docs/*.md: every relative markdown link ``[text](path#anchor)`` (the file exists, and
an anchor into a markdown file is one of its headings), every repository path in backticks or in a code block
(``cvfl/server/engine.py``, ``docs/outputs.md#degraded-runs``, ``experiments/*.toml``, and
``tests/test_trust.py::test_a_member_refuses_to_upload_to_an_impostor_head``: the file defines it), every dotted
module name (``cvfl.transport.guard``, ``cvfl.rounds.settlement.settle``: the module exists and defines the name)
and every decision (``decisions #57``: docs/decisions.md has it). Checked in the docstrings and comments of
``cvfl/``, ``tests/``, ``scripts/`` and ``examples/``: the same paths, modules and decisions. A path the docs name
on purpose although it is not in the repository (a file the user makes) is in :data:`NOT_IN_REPO`, with the reason.
"""

from __future__ import annotations

import ast
import io
import re
import tokenize
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from functools import cache
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
# deploy/k8s, not deploy: `kubectl logs deploy/cvfl-server` names a Deployment
TOP_DIRS = (
    "cvfl",
    "docs",
    "examples",
    "experiments",
    "scripts",
    "tests",
    "deploy/k8s",
    "docker",
    "proto",
    "requirements",
)
TOP_FILES = ("README.md", "Makefile", "pyproject.toml", ".dockerignore", ".gitignore")

#: paths the docs name that are not files of the repository, and why
NOT_IN_REPO = {
    "docker/.env": "the user's copy of docker/.env.example",
    "docker/my-config.yaml": "an override file the user writes (docs/docker.md shows it)",
    "cvfl/v1/cvfl.proto": "the proto's path below proto/, which protoc mirrors into cvfl/v1/",
}

LINK = re.compile(r"\[[^\]\n]*\]\(([^)\s]+)(?:\s+\"[^\"]*\")?\)")  # images too: ![a figure](figures/x.png)
CODE_SPAN = re.compile(r"(`+)(.+?)\1", re.S)
FENCE = re.compile(r"^ *```[^\n]*\n(.*?)^ *```", re.S | re.M)
_DIRS, _FILES = "|".join(map(re.escape, TOP_DIRS)), "|".join(map(re.escape, TOP_FILES))
PATH = re.compile(rf"(?<![\w./~$-])((?:{_DIRS})/[\w.*<>/-]*[\w*/]|{_FILES})(?:(::[\w\[\]-]+)|#([\w-]+))?")
MODULE = re.compile(r"(?<![\w./-])cvfl(?:\.[A-Za-z_]\w*)+(?![\w/-])")
DECISION = re.compile(r"\bdecisions?(?:\.md)?,? +#(\d+)(?:[–-](\d+))?")
FILE_SUFFIXES = {"proto", "py", "md", "toml", "yaml", "yml", "json", "jsonl", "npz", "txt", "pem", "crt", "key"}


@dataclass(frozen=True)
class Reference:
    """One pointer found in a file: where it is, what kind, and what it names."""

    source: Path
    line: int
    kind: str  # "link", "path", "module" or "decision"
    target: str

    def __str__(self) -> str:
        where = self.source.relative_to(ROOT) if self.source.is_relative_to(ROOT) else self.source
        return f"{where}:{self.line}: {self.kind} {self.target}"


def doc_pages(root: Path = ROOT) -> list[Path]:
    return [root / "README.md", *sorted((root / "docs").glob("*.md"))]


def slug(heading: str) -> str:
    """Return GitHub's anchor for a heading: lower case, punctuation dropped, spaces to hyphens."""
    text = re.sub(r"[`*_]|\[([^\]]*)\]\([^)]*\)", lambda m: m.group(1) or "", heading.strip()).lower()
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


@cache
def anchors(page: Path) -> set[str]:
    """Return the anchors of a markdown page: its headings' (outside code blocks, with GitHub's -1, -2 for
    repeats) and its ``<a id>`` anchors."""
    seen: dict[str, int] = {}
    found = set()
    text = FENCE.sub("", page.read_text())
    for heading in re.findall(r"^#{1,6} +(.+?) *#*$", text, re.M):
        base = slug(heading)
        found.add(f"{base}-{seen[base]}" if base in seen else base)
        seen[base] = seen.get(base, 0) + 1
    return found | set(re.findall(r'<a id="([\w-]+)"></a>', text))  # and anchors of their own (decisions: #d12)


@cache
def decision_numbers(root: Path = ROOT) -> set[int]:
    """Return the numbers of the decisions in docs/decisions.md (``12. **Title.** Text``)."""
    return {int(n) for n in re.findall(r"^(\d+)\. ", (root / "docs" / "decisions.md").read_text(), re.M)}


@cache
def logger_names(root: Path = ROOT) -> set[str]:
    """Return the names of cvfl's loggers: ``cvfl.wire`` names a logger, not a module."""
    return {
        name for p in (root / "cvfl").rglob("*.py") for name in re.findall(r'getLogger\("([\w.]+)"\)', p.read_text())
    }


def _decisions(source: Path, line: int, text: str) -> Iterator[Reference]:
    for match in DECISION.finditer(text):
        first, last = int(match.group(1)), int(match.group(2) or match.group(1))
        for number in range(first, last + 1):
            yield Reference(source, line + text.count("\n", 0, match.start()), "decision", f"#{number}")


def _line_of(text: str, offset: int) -> int:
    return text.count("\n", 0, offset) + 1


def markdown_references(page: Path) -> Iterator[Reference]:
    """Yield the links, repository paths and module names of a markdown page."""
    text = page.read_text()
    for match in LINK.finditer(text):
        target = match.group(1)
        if not re.match(r"[a-z][a-z+.-]*:", target):  # http:, https:, mailto: are not ours to check
            yield Reference(page, _line_of(text, match.start()), "link", target)
    spans = [(m.start(1), m.group(1)) for m in FENCE.finditer(text)]
    spans += [(m.start(2), m.group(2)) for m in CODE_SPAN.finditer(FENCE.sub(lambda m: " " * len(m.group(0)), text))]
    for start, span in spans:
        for match in PATH.finditer(span):
            yield Reference(page, _line_of(text, start + match.start()), "path", match.group(0))
        for match in MODULE.finditer(span):
            yield Reference(page, _line_of(text, start + match.start()), "module", match.group(0))
    yield from _decisions(page, 1, text)


def python_references(module: Path) -> Iterator[Reference]:
    """Yield the repository paths, module names and decisions named in a module's docstrings and comments."""
    source = module.read_text()
    texts: list[tuple[int, str]] = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, (ast.Module, ast.ClassDef, ast.FunctionDef, ast.AsyncFunctionDef)) and node.body:
            first = node.body[0]
            if (
                isinstance(first, ast.Expr)
                and isinstance(first.value, ast.Constant)
                and isinstance(first.value.value, str)
            ):
                texts.append((first.lineno, first.value.value))
    texts += [
        (token.start[0], token.string)
        for token in tokenize.generate_tokens(io.StringIO(source).readline)
        if token.type == tokenize.COMMENT
    ]
    for line, text in texts:
        for match in PATH.finditer(text):
            yield Reference(module, line + text.count("\n", 0, match.start()), "path", match.group(0))
        for match in MODULE.finditer(text):
            yield Reference(module, line + text.count("\n", 0, match.start()), "module", match.group(0))
        yield from _decisions(module, line, text)


def _defines(module: Path, name: str) -> bool:
    tree = ast.parse(module.read_text())
    for node in tree.body:
        if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)) and node.name == name:
            return True
        targets = (
            node.targets if isinstance(node, ast.Assign) else [node.target] if isinstance(node, ast.AnnAssign) else []
        )
        if any(isinstance(t, ast.Name) and t.id == name for t in targets):
            return True
        if isinstance(node, (ast.Import, ast.ImportFrom)) and any((a.asname or a.name) == name for a in node.names):
            return True
    return f'"{name}"' in module.read_text()  # a lazily exported name (cvfl/api.py's table)


def broken(reference: Reference, root: Path = ROOT) -> str | None:
    """Return why ``reference`` does not resolve, or None when it does."""
    if reference.kind == "decision":
        return None if int(reference.target[1:]) in decision_numbers(root) else "docs/decisions.md has no such decision"
    if reference.kind == "module":
        parts = reference.target.split(".")
        if parts[-1] in FILE_SUFFIXES or reference.target in logger_names(root):  # a file (cvfl.proto), a logger
            return None
        for cut in range(len(parts), 0, -1):
            base = root.joinpath(*parts[:cut])
            module = base / "__init__.py" if base.is_dir() else base.with_suffix(".py")
            if module.is_file():
                rest = parts[cut:]
                if not rest or _defines(module, rest[0]) or parts[:2] == ["cvfl", "v1"]:  # v1: generated names
                    return None
                return f"{'.'.join(parts[:cut])} defines no {rest[0]}"
        return "no such module"
    target, _, anchor = reference.target.partition("#")
    target, _, member = target.partition("::")
    if reference.kind == "link":
        path = (reference.source.parent / target).resolve() if target else reference.source
    else:
        if target.rstrip("/") in NOT_IN_REPO:
            return None
        path = root / target
    if "*" in target:
        return None if list(root.glob(target)) else "the pattern matches no file"
    if "<" in target:  # a placeholder (vehicle-<i>.crt): the directory must exist
        path = path.parent
    if not path.exists():
        return "no such file"
    if anchor and path.suffix == ".md" and anchor not in anchors(path):
        return f"{path.name} has no heading #{anchor}"
    if (
        member
        and path.suffix == ".py"
        and not re.search(rf"^\s*(?:async def|def|class) {re.escape(member)}\b", path.read_text(), re.M)
    ):
        return f"{path.name} defines no {member}"
    return None


def problems(references: Iterable[Reference], root: Path = ROOT) -> list[str]:
    return [f"{ref}: {why}" for ref in references if (why := broken(ref, root))]


def all_doc_references(root: Path = ROOT) -> list[Reference]:
    return [ref for page in doc_pages(root) for ref in markdown_references(page)]


def all_docstring_references(root: Path = ROOT) -> list[Reference]:
    """Return the references of the docstrings and comments of cvfl/ (but the generated cvfl/v1/), tests/,
    scripts/ and examples/."""
    modules = [
        p
        for room in ("cvfl", "tests", "scripts", "examples")
        for p in sorted((root / room).rglob("*.py"))
        if not p.is_relative_to(root / "cvfl" / "v1")
    ]
    return [ref for module in modules for ref in python_references(module)]


def test_every_link_path_and_module_of_the_readme_and_docs_resolves():
    references = all_doc_references()
    assert len(references) > 300, len(references)  # the pages were read at all
    assert not problems(references), "\n".join(problems(references))


def test_every_repository_path_module_and_decision_a_docstring_or_comment_names_resolves():
    references = all_docstring_references()
    assert len(references) > 30, len(references)
    assert not problems(references), "\n".join(problems(references))


def test_the_checks_fail_on_a_broken_link_anchor_path_module_decision_and_docstring(tmp_path):
    (tmp_path / "docs").mkdir()
    (tmp_path / "cvfl").mkdir()
    (tmp_path / "cvfl" / "__init__.py").write_text('"""The package; see docs/real.md and docs/gone.md."""\n')
    (tmp_path / "cvfl" / "engine.py").write_text("def run():\n    pass  # eq. 1, docs/real.md, decisions #2\n")
    (tmp_path / "docs" / "real.md").write_text("# Real\n\n## A heading\n")
    (tmp_path / "docs" / "decisions.md").write_text("# Decisions\n\n1. **One.** Text.\n")
    page = tmp_path / "docs" / "page.md"
    page.write_text(
        "# Page\n\n[ok](real.md) [ok](real.md#a-heading) [ok](#page) [site](https://example.org/x)\n"
        "[missing](nowhere.md) [no anchor](real.md#no-such-heading) [no local anchor](#nothing)\n"
        "`docs/real.md`, `cvfl/engine.py::run`, `cvfl.engine.run`, decision #1: fine; `cvfl/gone.py`, `cvfl/engine.py::walk`,\n"
        "`cvfl.engine.walk`, `cvfl.nothing`, `docs/*.txt` and decisions #1-2 are not.\n\n"
        "```sh\npython scripts/none.py\n```\n"
    )
    found = problems(markdown_references(page), tmp_path)
    assert sorted(line.split(": ", 1)[1] for line in found) == [
        "decision #2: docs/decisions.md has no such decision",
        "link #nothing: page.md has no heading #nothing",
        "link nowhere.md: no such file",
        "link real.md#no-such-heading: real.md has no heading #no-such-heading",
        "module cvfl.engine.walk: cvfl.engine defines no walk",
        "module cvfl.nothing: cvfl defines no nothing",
        "path cvfl/engine.py::walk: engine.py defines no walk",
        "path cvfl/gone.py: no such file",
        "path docs/*.txt: the pattern matches no file",
        "path scripts/none.py: no such file",
    ], found
    in_code = problems(
        [ref for m in sorted((tmp_path / "cvfl").glob("*.py")) for ref in python_references(m)], tmp_path
    )
    assert sorted(line.split(": ", 1)[1] for line in in_code) == [
        "decision #2: docs/decisions.md has no such decision",
        "path docs/gone.md: no such file",
    ], in_code


def test_a_heading_anchor_is_githubs():
    assert slug("`checkpoint.npz`") == "checkpointnpz"
    assert (
        slug("7. The opt-out: `--insecure`, for trusted networks only")
        == "7-the-opt-out---insecure-for-trusted-networks-only"
    )
    assert slug("Layout and tooling (issue 25)") == "layout-and-tooling-issue-25"


def test_the_readme_stays_a_five_minute_read():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 150, f"README.md has {len(lines)} lines: move the detail into a page of docs/"


def test_the_round_figure_shows_the_five_steps_as_messages_of_the_protocol():
    readme = (ROOT / "README.md").read_text()
    section = readme.split("## One round", 1)[1].split("\n## ", 1)[0]
    figure = re.search(r"```text\n(.*?)```", section, re.S).group(1)
    assert [int(n) for n in re.findall(r"^Step (\d)", figure, re.M)] == [1, 2, 3, 4, 5]
    head, *rows = figure.splitlines()
    assert all(who in head for who in ("MEC server", "cluster-head", "member")), head
    lifelines = [i for i, c in enumerate(rows[0]) if c == "│"]
    assert len(lifelines) == 3, rows[0]
    for row in rows:  # every row keeps the three lifelines, crossed by an arrow or ended by its head
        assert all(len(row) > c and row[c] in "│┼◄►" for c in lifelines), row
    proto = (ROOT / "proto" / "cvfl" / "v1" / "cvfl.proto").read_text()
    messages = set(re.findall(r"\b(EVALUATE|TRAIN|Feedback|Submit|Upload)\b", figure))
    assert messages == {"EVALUATE", "TRAIN", "Feedback", "Submit", "Upload"}, messages
    for name in messages:  # an instruction kind, a message or an RPC of the protocol
        assert re.search(rf"\b{name} = \d|message {name}\b|rpc {name}\(", proto), f"{name} is not in cvfl.proto"


def index_problems(text: str) -> list[str]:
    """Return what is wrong with the index of a decisions page: a decision without its row, a row without its
    decision or anchor, rows out of order."""
    numbered = [int(n) for n in re.findall(r"^(\d+)\. ", text, re.M)]
    rows = [int(n) for n in re.findall(r"^\| \[(\d+)\]\(#d\1\) \|", text, re.M)]
    anchors = {int(n) for n in re.findall(r'<a id="d(\d+)"></a>', text)}
    found = [f"decision {n} has no row in the index" for n in sorted(set(numbered) - set(rows))]
    found += [f"the index's row {n} names no decision" for n in sorted(set(rows) - set(numbered))]
    found += [f"decision {n} has no anchor d{n}" for n in sorted(set(numbered) - anchors)]
    return found + (["the index is not in the decisions' order"] if rows != sorted(rows) else [])


def test_every_decision_has_its_row_in_the_index_and_every_row_its_decision():
    text = (ROOT / "docs" / "decisions.md").read_text()
    assert len(re.findall(r"^\| \[\d+\]", text, re.M)) > 200
    assert not index_problems(text), "\n".join(index_problems(text))
    planted = '| [1](#d1) | One | current |\n| [3](#d3) | Three | current |\n\n<a id="d1"></a>\n\n1. **One.**\n\n2. **Two.**\n'
    assert index_problems(planted) == [
        "decision 2 has no row in the index",
        "the index's row 3 names no decision",
        "decision 2 has no anchor d2",
    ]
