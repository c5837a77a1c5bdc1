"""The files under the repo's configs/ (embodiments/*.yaml, train/*.yaml recipes), found from any install.

The files have one copy, inside the package as ``lerobot_temporalflow/configs`` (package data in pyproject.toml, so
the wheel and the sdist carry them); the repo's top-level ``configs`` is a relative symlink to it, the path the docs
write. A wheel install reads the package's folder, a checkout (editable install, PYTHONPATH) the top-level spelling
of the same folder. A shipped file resolves by its name from any working directory:

    lerobot-temporalflow-label ROOT libero_panda_agentview_eef_scenes.yaml
    lerobot-train --config_path=$(python -m lerobot_temporalflow.shipped_configs libero.yaml)
    python -m lerobot_temporalflow.shipped_configs          # every shipped file and where it is

Stdlib only: the LIBERO / ALOHA / SO-101 modules import it at start-up without the renderer's imports.
"""

from __future__ import annotations

import sys
from pathlib import Path

KINDS = {"embodiments": "embodiment", "train": "training recipe"}  # configs/<kind>/*.yaml -> what one file is
_PACKAGE = Path(__file__).resolve().parent


class ShippedConfigError(ValueError):
    pass


def shipped_configs_dir() -> Path:
    """The configs/ folder of this install: the package's own. In a checkout it is named by the top-level
    ``configs`` symlink, the path the docs write and users see; anything else by that name next to the package is
    not taken (next to a wheel, site-packages/configs would be whatever other distribution put a folder there)."""
    pkg, top = _PACKAGE / "configs", _PACKAGE.parent / "configs"
    if not (pkg / "embodiments").is_dir():
        raise ShippedConfigError(f"no shipped configs/ found (looked in {pkg}): the install is missing its package "
                                 "data")
    try:
        return top if top.is_dir() and top.resolve() == pkg.resolve() else pkg
    except (OSError, RuntimeError):  # a symlink loop next to the package (RuntimeError before Python 3.13)
        return pkg


def is_shipped(path) -> bool:
    """Whether ``path`` (a file or folder) lies inside this install's configs/: what a user writes there would list
    as a shipped file, and a wheel's copy is site-packages."""
    try:
        Path(path).resolve().relative_to(shipped_configs_dir().resolve())
    except (ValueError, ShippedConfigError):
        return False
    return True


def shipped_names(kind: str = "embodiments") -> list[str]:
    if kind not in KINDS:
        raise ShippedConfigError(f"config kind {kind!r}: expected one of {', '.join(KINDS)}")
    return sorted(p.name for p in (shipped_configs_dir() / kind).glob("*.yaml"))


def shipped_config(name: str, kind: str = "embodiments") -> Path:
    """configs/<kind>/<name> of this install (`name` with or without `.yaml`); an unknown name is one error listing
    the shipped ones."""
    names = shipped_names(kind)
    for n in (name, f"{name}.yaml"):
        if n in names:
            return shipped_configs_dir() / kind / n
    raise ShippedConfigError(f"{name!r} is neither a file nor a shipped {KINDS[kind]}; shipped: {', '.join(names)}")


def resolve_config(arg, kind: str = "embodiments") -> Path:
    """A config file as a user names it: a path that exists wins; else a bare file name (`aloha_top.yaml`) or the
    repo-relative path the docs write (`configs/embodiments/aloha_top.yaml`) is the shipped file, so the documented
    commands run from any working directory and from a wheel install."""
    p = Path(arg).expanduser()
    if p.is_file():
        return p
    if len(p.parts) == 1 or (not p.is_absolute() and p.parts[:-1] == ("configs", kind)):
        return shipped_config(p.name, kind)
    raise ShippedConfigError(f"{KINDS[kind]} file {p} does not exist (a shipped one is named by its file name "
                             f"alone: {', '.join(shipped_names(kind))})")


def main(argv=None) -> int:
    """Print the path of each named shipped file (embodiment or recipe), or list them all."""
    argv = sys.argv[1:] if argv is None else argv
    if not argv:
        for kind in KINDS:
            for n in shipped_names(kind):
                print(f"{kind}/{n}\t{shipped_configs_dir() / kind / n}")
        return 0
    try:
        for name in argv:
            hits = [shipped_configs_dir() / k / n for k in KINDS for n in shipped_names(k)
                    if n in (name, f"{name}.yaml")]
            if len(hits) != 1:  # none, or the same name in two kinds
                every = ", ".join(f"{k}/{n}" for k in KINDS for n in shipped_names(k))
                raise ShippedConfigError(f"{name!r} is not a shipped config file; shipped: {every}")
            print(hits[0])
    except ShippedConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    sys.exit(main())
