"""The hub card's install line names the repository from the installed distribution's metadata (pyproject's
[project.urls]), never a placeholder, and is the release line alone where the metadata has no Repository URL."""

from __future__ import annotations

import email.message
import tomllib
from importlib import metadata
from pathlib import Path
from types import SimpleNamespace

import pytest

from lerobot_temporalflow import model_card

REPO = Path(__file__).resolve().parents[1]
PYPROJECT = tomllib.loads((REPO / "pyproject.toml").read_text())
REPOSITORY = PYPROJECT["project"]["urls"]["Repository"]


def _cfg():
    """The fields card_section reads, for a config without history or queries (pi0.5 as is)."""
    return SimpleNamespace(history_mode="none", model_size="tiny", uses_history=False, uses_memory=False,
                           query_offsets=(), tokenizer_max_length=64, tokenizer_name="char")


def _metadata_of_this_pyprojects_urls(tmp_path: Path) -> metadata.PackageMetadata:
    """Core metadata setuptools writes for a throwaway project with this pyproject's name and [project.urls]
    (the installed .venv only shows a new table after a reinstall)."""
    from setuptools import build_meta

    urls = "\n".join(f'{k} = "{v}"' for k, v in PYPROJECT["project"]["urls"].items())
    (tmp_path / "pyproject.toml").write_text(
        f'[project]\nname = "{model_card.DISTRIBUTION}"\nversion = "0.0.0"\n\n[project.urls]\n{urls}\n\n'
        "[tool.setuptools]\npackages = []\n")
    out = tmp_path / "meta"
    out.mkdir()
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(tmp_path)
        dist_info = build_meta.prepare_metadata_for_build_wheel(str(out))
    return metadata.PathDistribution(out / dist_info).metadata


def _fake_metadata(monkeypatch, found):
    def fake(name):
        assert name == model_card.DISTRIBUTION
        if isinstance(found, Exception):
            raise found
        return found

    monkeypatch.setattr(model_card.metadata, "metadata", fake)


def test_install_line_names_the_pyproject_repository_through_the_installed_metadata(tmp_path, monkeypatch):
    _fake_metadata(monkeypatch, _metadata_of_this_pyprojects_urls(tmp_path))
    assert model_card.repository_url() == REPOSITORY
    assert model_card.install_line("0.1.0") == (
        f"pip install {model_card.DISTRIBUTION}==0.1.0   # or from its repository: pip install git+{REPOSITORY}")
    section = model_card.card_section(_cfg())
    assert f"pip install git+{REPOSITORY}" in section and "<repository url>" not in section


@pytest.mark.parametrize("found", [email.message.Message(), metadata.PackageNotFoundError("x")],
                         ids=["metadata-without-urls", "not-installed"])
def test_install_line_without_a_repository_url_is_the_release_alone(monkeypatch, found):
    _fake_metadata(monkeypatch, found)
    assert model_card.repository_url() is None
    assert model_card.install_line("0.1.0") == f"pip install {model_card.DISTRIBUTION}==0.1.0"
    assert "git+" not in model_card.card_section(_cfg())


def test_readme_installs_from_the_same_repository_url():
    assert f'pip install "git+{REPOSITORY}"' in (REPO / "README.md").read_text()
