"""Docs that cannot drift: docs/architecture.md names every module and every import-linter layer; the docs, the
README and the package refer to nothing outside the repository; no comment or docstring names an issue number."""

from __future__ import annotations

import ast
import io
import re
import tokenize
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "gamead"
ARCHITECTURE = ROOT / "docs" / "architecture.md"

OUTSIDE = (
    (re.compile(r"\.\./shared\b"), "the workspace's shared folder"),
    (re.compile(r"(?<![\w.-])/(work|home|root|Users)/"), "an absolute path on some machine"),
)
"""Patterns that point outside the repository, and what each one is."""
DESIGN_NOTE = re.compile(r"\bREFERENCE\b|\bDESIGN\b|\bSTYLE\.md\b")
"""The workspace's notes (REFERENCE.md, DESIGN.md, STYLE.md) by name: in prose, and in a module's comments and
docstrings (where a constant may be called REFERENCE)."""
ISSUE = re.compile(r"\bissues?\s+#?\d+|(?<![\w&#])#\d+\b", re.IGNORECASE)
"""An issue number: "issue 12", "issues 12 and 15", "#12"."""


def modules() -> list[str]:
    """Every module of the package as its path under gamead/ (`world/crowd.py`), packages' __init__ and __main__
    left out."""
    return sorted(
        p.relative_to(PACKAGE).as_posix()
        for p in PACKAGE.rglob("*.py")
        if p.name not in ("__init__.py", "__main__.py") and "__pycache__" not in p.parts
    )


def layers() -> list[str]:
    """The import-linter layers contract's layers, top first, without the `gamead.` prefix ("demo | study | ...")."""
    config = tomllib.loads((ROOT / "pyproject.toml").read_text())
    (contract,) = [c for c in config["tool"]["importlinter"]["contracts"] if c["type"] == "layers"]
    return [" | ".join(n.strip().removeprefix("gamead.") for n in layer.split("|")) for layer in contract["layers"]]


def checked_files() -> list[Path]:
    """README.md, every text file of docs/ and every .py of the package."""
    docs = [p for p in (ROOT / "docs").rglob("*") if p.is_file() and p.suffix in (".md", ".txt", ".py")]
    code = sorted(p for p in PACKAGE.rglob("*.py") if "__pycache__" not in p.parts)
    return [ROOT / "README.md", *sorted(docs), *code]


def outside_references(path: Path) -> list[str]:
    """'file:line: what' for each reference of `path` to something outside the repository."""
    hits = []
    prose = comments_and_docstrings(path) if path.suffix == ".py" else enumerate(path.read_text().splitlines(), 1)
    for number, text in prose:
        if DESIGN_NOTE.search(text):
            hits.append(f"{path.relative_to(ROOT)}:{number}: an outside design note: {text.strip()}")
    for number, line in enumerate(path.read_text().splitlines(), 1):
        where = f"{path.relative_to(ROOT)}:{number}"
        hits += [f"{where}: {what}: {line.strip()}" for pattern, what in OUTSIDE if pattern.search(line)]
        for target in re.findall(r"\]\(([^)#\s]+)", line) if path.suffix == ".md" else []:
            if "://" not in target and not (path.parent / target).resolve().is_relative_to(ROOT):
                hits.append(f"{where}: the link {target} leaves the repository")
    return hits


def comments_and_docstrings(path: Path) -> list[tuple[int, str]]:
    """(line, text) of every comment and every string statement (docstrings, attribute docstrings) of a module."""
    source = path.read_text()
    found = [
        (tok.start[0], tok.string)
        for tok in tokenize.generate_tokens(io.StringIO(source).readline)
        if tok.type == tokenize.COMMENT
    ]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Expr) and isinstance(node.value, ast.Constant) and isinstance(node.value.value, str):
            found += [(node.lineno + i, text) for i, text in enumerate(node.value.value.splitlines())]
    return sorted(found)


def test_modules_found() -> None:
    names = modules()
    assert "types.py" in names and "planning/motion_planner.py" in names, names


@pytest.mark.parametrize("module", modules())
def test_architecture_names_every_module(module: str) -> None:
    """docs/architecture.md names each module by its path under gamead/, in backquotes: `planning/risk.py`."""
    assert f"`{module}`" in ARCHITECTURE.read_text(), f"docs/architecture.md does not name `{module}`"


def test_architecture_lists_every_layer_in_order() -> None:
    """The layer diagram of docs/architecture.md has one line per layer of pyproject's contract, in its order."""
    text = ARCHITECTURE.read_text().splitlines()
    found = []
    for layer in layers():
        rows = [i for i, line in enumerate(text) if line == layer or line.startswith(layer + "  ")]
        assert rows, f"docs/architecture.md has no line starting with the layer {layer!r}"
        found.append(rows[0])
    assert found == sorted(found), "docs/architecture.md lists the layers in another order than pyproject.toml"


def test_no_reference_outside_the_repository() -> None:
    hits = [hit for path in checked_files() for hit in outside_references(path)]
    assert not hits, "references outside the repository:\n" + "\n".join(hits)


def test_no_issue_number_in_comments_or_docstrings() -> None:
    hits = [
        f"{path.relative_to(ROOT)}:{line}: {text.strip()}"
        for path in sorted(PACKAGE.rglob("*.py"))
        if "__pycache__" not in path.parts
        for line, text in comments_and_docstrings(path)
        if ISSUE.search(text)
    ]
    assert not hits, "issue numbers in comments or docstrings (say the fact instead):\n" + "\n".join(hits)
