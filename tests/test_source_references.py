"""What the code cites exists: every tests/ file a comment, docstring or shipped config names is in the repo (the
generated so101_front.yaml included), and nothing cites a "notes" file the repo does not have."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[1]
SOURCES = sorted(p for d in ("lerobot_temporalflow", "tests", "examples", "benchmarks") for p in (REPO / d).rglob("*")
                 if p.suffix in (".py", ".yaml") and "__pycache__" not in p.parts)
TEST_PATH = re.compile(r"\btests/[\w/]+\.py\b")
NOTES = re.compile(r"\bnotes(/| §|: )")  # `notes/...`, `notes §6`, `(notes: ...)`; not the embodiment's notes: field


def _missing_tests(text: str) -> list[str]:
    return sorted({m for m in TEST_PATH.findall(text) if not (REPO / m).is_file()})


def test_every_cited_test_file_exists():
    missing = {str(p.relative_to(REPO)): m for p in SOURCES if (m := _missing_tests(p.read_text()))}
    assert not missing, missing


def test_generated_so101_embodiment_names_only_existing_tests():
    from lerobot_temporalflow.sim import so101

    text = so101.embodiment_yaml_text({"width": 128, "height": 128, "fovy_deg": 45.0, "T_cam_from_base": np.eye(4)})
    assert TEST_PATH.search(text) and _missing_tests(text) == []


def test_nothing_cites_a_notes_file():
    cited = {str(p.relative_to(REPO)): [ln.strip() for ln in p.read_text().splitlines() if NOTES.search(ln)]
             for p in SOURCES if p != Path(__file__).resolve()}
    assert not {k: v for k, v in cited.items() if v}
