"""The documentation points inside the repository: cited method.md headings exist, relative links resolve."""

from __future__ import annotations

import re
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", REPO / "CHANGELOG.md", REPO / "bench" / "README.md", *sorted((REPO / "docs").glob("*.md"))]
DOCS += [REPO / "docs" / "results" / "README.md"]


def headings(path: Path) -> set[str]:
    return {line.lstrip("#").strip().lower() for line in path.read_text().splitlines() if line.startswith("#")}


def test_cited_method_headings_exist() -> None:
    """Every ``docs/method.md, "<heading>"`` in the package names a heading of docs/method.md."""
    known = headings(REPO / "docs" / "method.md")
    cited: dict[str, str] = {}
    for source in (REPO / "src").rglob("*.py"):
        for heading in re.findall(r'docs/method\.md, "([^"]+)"', source.read_text()):
            cited[" ".join(heading.split())] = str(source.relative_to(REPO))  # a docstring may wrap it
    assert len(cited) >= 5
    missing = {heading: where for heading, where in cited.items() if heading.lower() not in known}
    assert not missing, missing


def test_relative_links_resolve() -> None:
    """Every relative Markdown link of the README and the docs points at a file of the repository."""
    checked = 0
    for doc in DOCS:
        if not doc.exists():
            continue
        for target in re.findall(r"\]\(([^)#\s]+)(?:#[^)]*)?\)", doc.read_text()):
            if "://" in target:
                continue
            assert (doc.parent / target).exists(), f"{doc.relative_to(REPO)} links to a missing {target}"
            checked += 1
    assert checked >= 15
