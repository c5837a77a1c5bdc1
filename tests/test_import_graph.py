"""The package's import graph has no cycles: every `import` / `from ... import` in every module of
`lerobot_temporalflow` (at module level and inside functions: a lazy import is an edge too), resolved to the
package's own modules. A simulator adapter does not import the experiment that uses it; a loader does not import
the module that imports it back."""

from __future__ import annotations

import ast
from pathlib import Path

import lerobot_temporalflow

PACKAGE = "lerobot_temporalflow"
ROOT = Path(lerobot_temporalflow.__file__).resolve().parent


def package_modules(root: Path = ROOT, package: str = PACKAGE) -> dict[str, Path]:
    """Dotted module name -> file, for every `.py` under `root` (a package is its `__init__.py`)."""
    modules = {}
    for path in sorted(root.rglob("*.py")):
        parts = list(path.relative_to(root).with_suffix("").parts)
        if parts[-1] == "__init__":
            parts = parts[:-1]
        modules[".".join([package, *parts])] = path
    return modules


def _resolve_relative(module: str, is_package: bool, level: int, name: str | None) -> str:
    """The absolute name of `from <level dots><name> import ...` written in `module`."""
    base = module.split(".") if is_package else module.split(".")[:-1]
    if level > 1:
        base = base[: len(base) - (level - 1)]
    return ".".join([*base, name] if name else base)


def _owning_module(name: str, modules: dict[str, Path]) -> str | None:
    """`name` if it is a module of the package, else its longest prefix that is one (None outside the package)."""
    while name:
        if name in modules:
            return name
        name = name.rpartition(".")[0]
    return None


def import_edges(modules: dict[str, Path]) -> dict[str, set[str]]:
    """module -> the package modules it imports. `import a.b.c` imports `a.b.c`; `from a.b import c` imports the
    submodule `a.b.c` when there is one, else `a.b` (a name defined there). A package is its `__init__.py`."""
    edges: dict[str, set[str]] = {m: set() for m in modules}
    for module, path in modules.items():
        is_package = path.name == "__init__.py"
        for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
            targets = []
            if isinstance(node, ast.Import):
                targets = [alias.name for alias in node.names]
            elif isinstance(node, ast.ImportFrom):
                source = (_resolve_relative(module, is_package, node.level, node.module) if node.level
                          else node.module)
                for alias in node.names:
                    sub = f"{source}.{alias.name}"
                    targets.append(sub if sub in modules else source)
            for target in targets:
                owner = _owning_module(target, modules)
                if owner is not None and owner != module:
                    edges[module].add(owner)
    return edges


def find_cycles(edges: dict[str, set[str]]) -> list[list[str]]:
    """Every elementary cycle reachable in a DFS, each once, as [a, b, ..., a] starting at its smallest node."""
    cycles: set[tuple[str, ...]] = set()
    for start in sorted(edges):
        # DFS from `start` through nodes greater than it only: each cycle is found from its smallest node.
        stack = [(start, iter(sorted(edges[start])))]
        path = [start]
        on_path = {start}
        while stack:
            node, children = stack[-1]
            child = next(children, None)
            if child is None:
                stack.pop()
                on_path.discard(path.pop())
            elif child == start:
                cycles.add((*path, start))
            elif child > start and child not in on_path:
                stack.append((child, iter(sorted(edges.get(child, ())))))
                path.append(child)
                on_path.add(child)
    return [list(c) for c in sorted(cycles)]


def test_the_cycle_finder_finds_cycles_in_a_synthetic_graph():
    edges = {"a": {"b"}, "b": {"c"}, "c": {"a", "d"}, "d": {"d2"}, "d2": {"d"}, "e": {"a"}}
    assert find_cycles(edges) == [["a", "b", "c", "a"], ["d", "d2", "d"]]
    assert find_cycles({"a": {"b"}, "b": {"c"}, "c": set()}) == []


def test_the_edge_reader_sees_lazy_relative_and_from_imports(tmp_path):
    pkg = tmp_path / "pkg"
    (pkg / "sub").mkdir(parents=True)
    (pkg / "__init__.py").write_text("from .a import thing\n")
    (pkg / "a.py").write_text("def f():\n    from pkg.sub import b\n")
    (pkg / "sub" / "__init__.py").write_text("")
    (pkg / "sub" / "b.py").write_text("from .. import a\nfrom ..a import f\nimport os\nimport pkg.sub\n")
    (pkg / "sub" / "c.py").write_text("from pkg.sub import NAME\n")
    modules = package_modules(pkg, "pkg")
    edges = import_edges(modules)
    assert edges == {"pkg": {"pkg.a"}, "pkg.a": {"pkg.sub.b"}, "pkg.sub": set(), "pkg.sub.b": {"pkg.a", "pkg.sub"},
                     "pkg.sub.c": {"pkg.sub"}}
    assert find_cycles(edges) == [["pkg.a", "pkg.sub.b", "pkg.a"]]


def test_the_package_has_no_import_cycles():
    modules = package_modules()
    assert f"{PACKAGE}.sim.so101" in modules and f"{PACKAGE}.data.embodiment" in modules  # the walk saw the tree
    edges = import_edges(modules)
    assert f"{PACKAGE}.data.label_store" in edges[f"{PACKAGE}.data"]  # and read the imports
    cycles = find_cycles(edges)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_only_the_experiments_import_the_experiment_runners():
    """The runners and the analyses of what they measure sit in one subpackage that says what they are; the policy,
    the labelling and the simulator adapters never import it (the examples and benchmarks do). The sweep's env and
    recorder (sim/so101_sweep) are what experiments/so101_sweep_analysis reads, never the other way round."""
    modules = package_modules()
    runners = {m for m in modules if m.startswith(f"{PACKAGE}.experiments")}
    expected = ("so101_runs", "cli_runs", "so101_sweep_analysis", "so101_sweep_runner")
    assert {f"{PACKAGE}.experiments.{m}" for m in expected} <= runners
    edges = import_edges(modules)
    assert f"{PACKAGE}.sim.so101_sweep" in edges[f"{PACKAGE}.experiments.so101_sweep_analysis"]  # the one direction
    importers = sorted(m for m, targets in edges.items() if targets & runners and m not in runners)
    assert not importers, f"modules outside experiments/ import the runners: {importers}"


MODEL = ("modeling_temporalflow", "temporal_model", "temporal")  # the policy, the model and its temporal modules


def _reachable(edges: dict[str, set[str]], starts) -> set[str]:
    seen, todo = set(starts), list(starts)
    while todo:
        for target in edges.get(todo.pop(), ()):
            if target not in seen:
                seen.add(target)
                todo.append(target)
    return seen


def test_the_model_imports_nothing_from_data():
    """The flow labels join the batch on the dataset side (data/training_labels.py, through the make_dataset hook):
    the model reads batch[flow_key(rho)] and no module it imports, directly or through others, is in data/."""
    modules = package_modules()
    model = {m for m in modules for name in MODEL
             if m == f"{PACKAGE}.{name}" or m.startswith(f"{PACKAGE}.{name}.")}
    assert {f"{PACKAGE}.modeling_temporalflow", f"{PACKAGE}.temporal_model", f"{PACKAGE}.temporal"} <= model
    edges = import_edges(modules)
    data = f"{PACKAGE}.data"
    reached = sorted(m for m in _reachable(edges, model) if m == data or m.startswith(data + "."))
    paths = {m: next(src for src in sorted(model) if m in _reachable(edges, [src])) for m in reached}
    assert not reached, "the model reaches data/: " + ", ".join(f"{m} (from {src})" for m, src in paths.items())


BENCHMARKS = ROOT.parent / "benchmarks"


def _imported_roots(path: Path) -> set[str]:
    """The top-level names `path` imports (`import a.b` and `from a.b import c` both give `a`; relative imports
    none), at module level and inside functions."""
    roots = set()
    for node in ast.walk(ast.parse(path.read_text(), filename=str(path))):
        if isinstance(node, ast.Import):
            roots.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and not node.level and node.module:
            roots.add(node.module.split(".")[0])
    return roots


def test_the_import_reader_sees_lazy_test_imports(tmp_path):
    bench = tmp_path / "b.py"
    bench.write_text("import os\ndef f():\n    from tests.policy.tiny import make_dataset\n    import tests.x\n")
    assert _imported_roots(bench) == {"os", "tests"}


def test_no_benchmark_imports_the_tests():
    """What a benchmark builds (the toy and LIBERO-like datasets, the loopback server and robot) comes from the
    package (data/synthetic.py, inference/loopback.py), never from tests/; nor does any benchmark run a test module
    (`python -m tests...`)."""
    files = sorted(BENCHMARKS.glob("*.py"))
    assert files, BENCHMARKS
    importers = [str(p.relative_to(BENCHMARKS.parent)) for p in files if "tests" in _imported_roots(p)]
    runners = [str(p.relative_to(BENCHMARKS.parent)) for p in sorted(BENCHMARKS.iterdir())
               if p.is_file() and "-m tests." in p.read_text(errors="replace")]
    assert not importers and not runners, f"benchmarks that import tests/: {importers + runners}"
