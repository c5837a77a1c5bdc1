"""lerobot_glue: every LeRobot name the plugin replaces is a row of one table, still has the parameters its wrapper
was written against, and is replaced nowhere else."""

import re
from pathlib import Path

import pytest

import lerobot_temporalflow
from lerobot_temporalflow import lerobot_glue
from lerobot_temporalflow.lerobot_glue import SUBSTITUTIONS, parameters_of, substitute, substituted, upstream

PACKAGE = Path(lerobot_temporalflow.__file__).parent


@pytest.mark.parametrize("row", SUBSTITUTIONS, ids=lambda r: r.key)
def test_every_upstream_symbol_keeps_the_parameters_its_wrapper_was_written_against(row):
    assert parameters_of(upstream(row.module, row.name)) == row.parameters, (
        f"{row.key} changed its parameters since LeRobot {lerobot_glue.TESTED_LEROBOT}: review {row.by}'s wrapper")


def test_the_installed_plugin_replaced_exactly_the_table_and_every_binding():
    import importlib

    from lerobot_temporalflow.inference.remote_client import install_rollout_hook

    lerobot_temporalflow.register()
    install_rollout_hook()
    for row in SUBSTITUTIONS:
        owner = importlib.import_module(row.module)
        original = upstream(row.module, row.name)
        if row.temporary:
            assert getattr(owner, row.name) is original, f"{row.key} left substituted outside a model build"
            continue
        replacement = getattr(owner, row.name)
        assert replacement is not original, f"{row.key} was not replaced"
        if hasattr(replacement, "__wrapped__"):
            assert replacement.__wrapped__ is original  # a wrapper around the upstream function, not a copy
        for binder in row.reexported_by:
            assert getattr(importlib.import_module(binder), row.name) is replacement, f"{binder}.{row.name}"


def test_substitution_is_idempotent_and_refuses_names_outside_the_table():
    import draccus

    lerobot_temporalflow.register()
    before = draccus.parse
    substitute("draccus", "parse", lambda original: (lambda *a, **k: None))  # already replaced: no second wrapper
    assert draccus.parse is before
    with pytest.raises(KeyError, match="draccus.load is not in lerobot_glue.SUBSTITUTIONS"):
        substitute("draccus", "load", lambda original: original)
    with pytest.raises(ValueError, match="use lerobot_glue.substituted"):
        substitute("lerobot.policies.pi05.modeling_pi05", "get_gemma_config", lambda original: original)


def test_a_temporary_substitution_is_restored_when_the_build_fails():
    from lerobot.policies.pi05 import modeling_pi05

    original = modeling_pi05.get_gemma_config
    with pytest.raises(RuntimeError, match="build failed"):
        with substituted("lerobot.policies.pi05.modeling_pi05", {"get_gemma_config": lambda variant: None}):
            assert modeling_pi05.get_gemma_config is not original
            raise RuntimeError("build failed")
    assert modeling_pi05.get_gemma_config is original
    with pytest.raises(ValueError, match="permanent substitutions"):
        with substituted("draccus", {"parse": None}):
            pass


# module-attribute assignments into LeRobot / transformers / draccus objects, and transformers' attention switch
_ASSIGNMENT = re.compile(r"^\s*(?:[a-z_]*(?:factory|context|train_utils|modeling_pi05|lerobot_\w+|draccus|"
                         r"eval_script|train_script|datasets|policies))\.[A-Za-z_]\w*\s*=[^=]"
                         r"|_attn_implementation\s*=[^=]", re.MULTILINE)


def test_no_module_outside_the_glue_replaces_an_upstream_name():
    offenders = {}
    for path in PACKAGE.rglob("*.py"):
        if path.name == "lerobot_glue.py":
            continue
        hits = [m.group(0).strip() for m in _ASSIGNMENT.finditer(path.read_text())]
        if hits:
            offenders[str(path.relative_to(PACKAGE))] = hits
    assert not offenders, f"upstream names replaced outside lerobot_glue: {offenders}"
