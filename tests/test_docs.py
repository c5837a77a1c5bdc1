"""The README stays a guide (under 400 lines), its links and the docs' links resolve, and every console script the
docs name is one the package installs."""

from __future__ import annotations

import re
import tomllib
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
DOCS = [REPO / "README.md", *sorted((REPO / "docs").glob("*.md"))]


def test_readme_is_a_guide_under_400_lines():
    lines = (REPO / "README.md").read_text().splitlines()
    assert len(lines) < 400, len(lines)
    setup = re.search(r"```bash\n(.*?)```", "\n".join(lines), re.S).group(1).split("\n")
    assert [ln for ln in setup if ln.strip()] == ["make quickstart", "make test"]  # the two set-up commands


def _anchors(text: str) -> set[str]:
    """GitHub's heading anchors: lower case, punctuation dropped, spaces to '-'."""
    out = set()
    for heading in re.findall(r"^#+ (.+)$", text, re.M):
        out.add(re.sub(r"[^\w\- ]", "", heading.strip().lower()).replace(" ", "-"))
    return out


def test_every_relative_link_and_anchor_resolves():
    broken = []
    for doc in DOCS:
        text = doc.read_text()
        for target in re.findall(r"\]\(([^)\s]+)\)", text):
            if re.match(r"[a-z]+://", target):
                continue
            path, _, anchor = target.partition("#")
            dest = (doc.parent / path).resolve() if path else doc
            if not dest.exists():
                broken.append(f"{doc.relative_to(REPO)}: {target} (no {path})")
            elif anchor and dest.suffix == ".md" and anchor not in _anchors(dest.read_text()):
                broken.append(f"{doc.relative_to(REPO)}: {target} (no heading #{anchor})")
    assert not broken, broken


def test_every_console_script_the_docs_name_is_installed():
    scripts = set(tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"])
    named = set()
    for doc in DOCS:
        named |= set(re.findall(r"\blerobot-temporalflow-[a-z]+\b", doc.read_text()))
    assert named and named <= scripts, sorted(named - scripts)
