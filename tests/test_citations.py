"""Code and the docs users read cite what a reader can open: docs/ files and their sections, never a
ticket number ("issue 9") or a document that is not in the repository ("TRAIN_CONTRACT item 7")."""

from __future__ import annotations

import re
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
CODE_DIRS = ("commnav", "scenes", "tasks", "policies", "eval", "commnav_cli", "tests")
#: Research logs and benchmark history under docs/results and docs/bench record what happened when; the
#: guide and the reference (README.md, docs/*.md) and the code must not send readers to tickets.
USER_DOCS = ("README.md", *(f"docs/{p.name}" for p in sorted((ROOT / "docs").glob("*.md"))))
TICKET = re.compile(r"\b[Ii]ssue \d+|\bTRAIN_CONTRACT\b|\(issue \d+\)")
SECTION_CITE = re.compile(r'(docs/[\w/]+\.md|README(?:\.md)?) "([^"]+)"')


def _files():
    for d in CODE_DIRS:
        yield from sorted((ROOT / d).rglob("*.py"))
    for rel in USER_DOCS:
        yield ROOT / rel


def _headings(path: Path) -> list[str]:
    return [
        m.strip("# ").strip() for m in re.findall(r"^#+ .*$", path.read_text(encoding="utf-8"), flags=re.M)
    ]


def test_no_ticket_numbers_in_code_or_user_docs():
    bad = []
    for path in _files():
        for n, line in enumerate(path.read_text(encoding="utf-8").splitlines(), 1):
            if TICKET.search(line) and path.name != "test_citations.py":
                bad.append(f"{path.relative_to(ROOT)}:{n}: {line.strip()[:90]}")
    assert not bad, "cite a docs/ section instead of a ticket:\n" + "\n".join(bad)


def test_cited_doc_sections_exist():
    bad = []
    for path in _files():
        for doc, section in SECTION_CITE.findall(path.read_text(encoding="utf-8")):
            target = ROOT / ("README.md" if doc.startswith("README") else doc)
            if not target.is_file() or not any(h.startswith(section) for h in _headings(target)):
                bad.append(f'{path.relative_to(ROOT)} cites {doc} "{section}"')
    assert not bad, bad
