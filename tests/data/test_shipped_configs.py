"""configs/ ships with the package: every embodiment and recipe resolves by its file name from any working
directory, in a checkout, an editable install and a wheel install (lerobot_temporalflow/shipped_configs.py). The files
live in lerobot_temporalflow/configs/; the top-level configs is a relative symlink to them."""

import fnmatch
import json
import os
import shutil
import subprocess
import sys
import sysconfig
import tarfile
import tomllib
import zipfile
from pathlib import Path

import pytest
import yaml
from lerobot_temporalflow.data.synthetic import make_libero_like_dataset
from data_fixtures import REPO

from lerobot_temporalflow import shipped_configs
from lerobot_temporalflow.data.embodiment import Embodiment, EmbodimentError
from lerobot_temporalflow.data.scenes import load_embodiment
from lerobot_temporalflow.shipped_configs import resolve_config, shipped_config, shipped_names

EMBODIMENTS = sorted(p.name for p in (REPO / "configs" / "embodiments").glob("*.yaml"))
RECIPES = sorted(p.name for p in (REPO / "configs" / "train").glob("*.yaml"))


def test_every_shipped_file_resolves_by_name_from_another_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    assert shipped_names("embodiments") == EMBODIMENTS and shipped_names("train") == RECIPES
    for name in EMBODIMENTS:
        want = REPO / "configs" / "embodiments" / name  # a checkout names them by the top-level symlink
        assert load_embodiment(name).path == want
        assert resolve_config(f"configs/embodiments/{name}") == resolve_config(Path(name).stem) == shipped_config(name)
    for name in RECIPES:
        assert resolve_config(name, "train") == REPO / "configs" / "train" / name
    scenes = load_embodiment("libero_panda_agentview_eef_scenes.yaml")
    assert {m.path for m in scenes.members.values()} == {
        REPO / "configs" / "embodiments" / f for f in yaml.safe_load(
            (REPO / "configs" / "embodiments" / "libero_panda_agentview_eef_scenes.yaml").read_text()
        )["scenes"]["embodiments"].values()}


def test_a_user_file_that_exists_wins_over_the_shipped_one(tmp_path, monkeypatch):
    raw = yaml.safe_load(shipped_config("libero_panda_agentview.yaml").read_text())
    (tmp_path / "libero_panda_agentview.yaml").write_text(yaml.safe_dump({**raw, "name": "mine"}))
    monkeypatch.chdir(tmp_path)
    emb = Embodiment.load("libero_panda_agentview.yaml")
    assert (emb.name, emb.path) == ("mine", Path("libero_panda_agentview.yaml"))


def test_an_unknown_name_is_one_error_listing_the_shipped_files(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(EmbodimentError) as e:
        Embodiment.load("libero_panda.yaml")
    assert str(e.value) == ("'libero_panda.yaml' is neither a file nor a shipped embodiment; shipped: "
                            + ", ".join(EMBODIMENTS))
    with pytest.raises(EmbodimentError, match=r"^embodiment file other/x.yaml does not exist \(a shipped one is named "
                                              r"by its file name alone: aloha_top.yaml, "):
        Embodiment.load("other/x.yaml")


def test_a_user_scene_set_may_name_shipped_members(tmp_path, monkeypatch):
    """A scene set written beside the user's data, whose members are the shipped files (a sibling file of the same
    name would win, as for the labeller's argument)."""
    (tmp_path / "mine_scenes.yaml").write_text(yaml.safe_dump({"scenes": {"from_task": "table", "embodiments": {
        "a": "libero_panda_agentview.yaml", "b": "libero_panda_agentview_floor.yaml"}, "tasks": {"reach": "a"}}}))
    monkeypatch.chdir(tmp_path)
    s = load_embodiment("mine_scenes.yaml")
    assert s.members["b"].path == shipped_config("libero_panda_agentview_floor.yaml")
    assert s.scene_of("Reach.") == "a"


def test_the_module_prints_a_recipe_path_for_lerobot_train(capsys):
    assert shipped_configs.main(["libero.yaml"]) == 0
    assert capsys.readouterr().out == f"{shipped_config('libero.yaml', 'train')}\n"
    assert shipped_configs.main(["nope.yaml"]) == 2
    assert "shipped: embodiments/aloha_top.yaml, " in capsys.readouterr().err


PACKAGE_CONFIGS = REPO / "lerobot_temporalflow" / "configs"
CONFIG_FILES = sorted(p.relative_to(PACKAGE_CONFIGS).as_posix() for p in PACKAGE_CONFIGS.rglob("*")
                      if p.is_file() and "__pycache__" not in p.parts)


def test_the_configs_live_in_the_package_and_the_top_level_is_a_relative_symlink():
    """The repo's top level holds no packaging file of its own (no setup.py, no MANIFEST.in): the configs are the
    package's data, and configs/ at the top is a relative symlink, in the tree and in git (so `git archive` and a
    clone keep it)."""
    assert not (REPO / "setup.py").exists() and not (REPO / "MANIFEST.in").exists()
    top = REPO / "configs"
    assert top.is_symlink() and os.readlink(top) == "lerobot_temporalflow/configs"
    assert top.resolve() == PACKAGE_CONFIGS.resolve() and PACKAGE_CONFIGS.is_dir() and not PACKAGE_CONFIGS.is_symlink()
    assert shipped_configs.shipped_configs_dir() == top  # a checkout names the files by the path the docs write
    if shutil.which("git") is None or not (REPO / ".git").exists():
        pytest.skip("not a git checkout")
    entry = subprocess.run(["git", "ls-files", "-s", "--", "configs"], cwd=REPO, capture_output=True, text=True,
                           check=True).stdout.split()
    assert entry[0] == "120000", entry  # a symlink in the index, not a folder of copies
    target = subprocess.run(["git", "cat-file", "-p", entry[1]], cwd=REPO, capture_output=True, text=True,
                            check=True).stdout
    assert target == "lerobot_temporalflow/configs"


def test_both_spellings_of_a_shipped_file_are_shipped():
    """What refuses writing into the shipped configs (calibration_check.write_refined_yaml) asks is_shipped: the
    top-level symlink and the package folder are the same files."""
    for d in (REPO / "configs", PACKAGE_CONFIGS):
        assert shipped_configs.is_shipped(d) and shipped_configs.is_shipped(d / "embodiments" / "so101_front.yaml")
        assert shipped_configs.is_shipped(d / "embodiments" / "new_refined.yaml")  # not there yet: still inside
    assert not shipped_configs.is_shipped(REPO) and not shipped_configs.is_shipped(REPO / "lerobot_temporalflow")


def test_pyproject_ships_every_subpackage_and_every_config_file():
    """The package list is explicit (pyproject.toml): a new subpackage, or a config file the package-data globs
    miss, would be left out of the wheel without a word."""
    st = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    from setuptools import find_packages

    found = find_packages(str(REPO), include=["lerobot_temporalflow*", "lerobot_policy_temporalflow*"])
    assert sorted(set(found) - set(st["packages"])) == []
    # the flat layout said explicitly and nothing mapped: the editable install is then a plain .pth (no warning)
    assert st["package-dir"] == {"": "."}
    assert CONFIG_FILES
    for rel in CONFIG_FILES:
        folder, name = rel.rsplit("/", 1)
        pkg = ".".join(("lerobot_temporalflow.configs", *folder.split("/")))
        assert pkg in st["packages"], rel  # listed, or setuptools warns that it drops the folder
        assert any(fnmatch.fnmatch(name, g) for g in st["package-data"].get(pkg, [])), rel


# ---------------------------------------------------------------------------------------------- installs
def _venv(where: Path) -> tuple[Path, Path]:
    """A venv that sees this venv's dependencies but not its editable install of the project: a plain path line
    (the .pth files of that directory, among them the editable finder's, are not run)."""
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(where)], check=True, timeout=120)
    py = where / "bin" / "python"
    site = Path(subprocess.run([str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
                               check=True, capture_output=True, text=True).stdout.strip())
    deps = {sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]}
    (site / "_project_deps.pth").write_text("".join(f"{d}\n" for d in sorted(deps)))
    return py, site


def _run(cmd, cwd, env, timeout=240, quiet=False) -> str:
    res = subprocess.run([str(c) for c in cmd], cwd=cwd, env=env, capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, f"{cmd}\n{res.stdout[-3000:]}\n{res.stderr[-3000:]}"
    if quiet:  # what `make venv` shows (pip -q): nothing, in particular no setuptools editable-finder warning
        assert "Warning" not in res.stderr and "Please be careful" not in res.stderr, res.stderr[-3000:]
    return res.stdout


# an install's view: where the package, a recipe, a scene set's members and the recorders' embodiments are; which
# editable finder loaded
PROBE = """
import json, sys
import lerobot_temporalflow
from lerobot_temporalflow.data.scenes import load_embodiment
from lerobot_temporalflow.shipped_configs import resolve_config
from lerobot_temporalflow.sim import aloha, libero
scenes = load_embodiment("libero_panda_agentview_eef_scenes.yaml")
print(json.dumps({"package": lerobot_temporalflow.__file__, "recipe": str(resolve_config("libero.yaml", "train")),
                  "members": sorted({str(m.path) for m in scenes.members.values()}),
                  "recorders": [str(aloha.EMBODIMENT), str(libero.EMBODIMENT_YAML)],
                  "editable": sorted(m for m in sys.modules if m.startswith("__editable__"))}))
"""


@pytest.mark.slow
@pytest.mark.timeout(600)
def test_a_wheel_install_labels_with_a_shipped_embodiment_by_name(tmp_path):
    """README's first install line is a non-editable install: build the wheel, install it into a fresh venv and run
    the labeller's console script from outside the checkout with a bare shipped name. An editable install of the
    same tree resolves the same names to its checkout's configs/."""
    src = tmp_path / "src"  # a copy: the build writes build/ and *.egg-info into the tree it builds
    src.mkdir()
    skip = shutil.ignore_patterns("__pycache__", "*.pyc", "*.egg-info")
    for name in ("pyproject.toml", "README.md"):
        shutil.copy(REPO / name, src / name)
    for name in ("lerobot_temporalflow", "lerobot_policy_temporalflow"):
        shutil.copytree(REPO / name, src / name, ignore=skip)
    (src / "configs").symlink_to(os.readlink(REPO / "configs"))  # the checkout's symlink, as a clone has it
    env = {k: v for k, v in os.environ.items() if k not in ("PYTHONPATH", "PYTHONHOME")}
    env["PYTHONNOUSERSITE"] = "1"
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    pip = ["-m", "pip", "--disable-pip-version-check"]
    # offline CI: the build runs on this venv's setuptools, checked against build-system.requires
    _run([sys.executable, *pip, "wheel", "--no-deps", "--no-index", "--no-build-isolation",
          "--check-build-dependencies", src, "-w", tmp_path / "dist"], elsewhere, env)
    (wheel,) = (tmp_path / "dist").glob("lerobot_policy_temporalflow-*.whl")
    with zipfile.ZipFile(wheel) as z:
        in_wheel = sorted(n.removeprefix("lerobot_temporalflow/configs/") for n in z.namelist()
                          if n.startswith("lerobot_temporalflow/configs/"))
    assert in_wheel == CONFIG_FILES
    # the sdist (what `pip install <sdist>` and PyPI builds from) carries them too, inside the package
    sdist = _run([sys.executable, "-c", "import sys; from setuptools import build_meta as b; "
                  "print(b.build_sdist(sys.argv[1]))", tmp_path / "sdist"], src, env).strip().splitlines()[-1]
    with tarfile.open(tmp_path / "sdist" / sdist) as t:
        prefix = f"{sdist.removesuffix('.tar.gz')}/lerobot_temporalflow/configs/"
        in_sdist = sorted(m.name.removeprefix(prefix) for m in t.getmembers() if m.isfile()
                          and m.name.startswith(prefix))
    assert in_sdist == CONFIG_FILES
    py, site = _venv(tmp_path / "wheel_venv")
    _run([py, *pip, "install", "--no-deps", "--no-index", "--ignore-installed", wheel], elsewhere, env)

    seen = json.loads(_run([py, "-c", PROBE], elsewhere, env).strip().splitlines()[-1])
    shipped = site / "lerobot_temporalflow" / "configs"
    assert seen["package"] == str(site / "lerobot_temporalflow" / "__init__.py") and seen["editable"] == []
    assert seen["recipe"] == str(shipped / "train" / "libero.yaml")
    assert seen["members"] and all(Path(m).parent == shipped / "embodiments" for m in seen["members"])
    recorders = [shipped / "embodiments" / n for n in ("aloha_top.yaml", "libero_panda_agentview.yaml")]
    assert seen["recorders"] == [str(p) for p in recorders]  # `sim.aloha record --label` used to end in a traceback

    root = make_libero_like_dataset(tmp_path / "libero_tiny", lengths=(20,))
    _run([py.parent / "lerobot-temporalflow-label", root, "libero_panda_agentview.yaml", "--num-workers", "1",
          "--no-progress"], elsewhere, env)
    manifest = json.loads((root / "temporal_flow" / "manifest.json").read_text())
    assert manifest["embodiment"]["file"] == str(shipped / "embodiments" / "libero_panda_agentview.yaml")

    py, site = _venv(tmp_path / "editable_venv")
    _run([py, *pip, "install", "-q", "--no-deps", "--no-index", "--ignore-installed", "--no-build-isolation", "-e",
          src], elsewhere, env, quiet=True)
    (pth,) = site.glob("__editable__*")  # a plain path line, no meta-path finder module beside it
    assert pth.suffix == ".pth" and pth.read_text().strip() == str(src)
    seen = json.loads(_run([py, "-c", PROBE], elsewhere, env).strip().splitlines()[-1])
    assert seen["package"] == str(src / "lerobot_temporalflow" / "__init__.py") and seen["editable"] == []
    assert seen["recipe"] == str(src / "configs" / "train" / "libero.yaml")
    assert seen["members"] and all(Path(m).parent == src / "configs" / "embodiments" for m in seen["members"])
