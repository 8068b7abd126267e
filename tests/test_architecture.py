"""The layout rules of docs/architecture.md, checked on the source."""

import ast
import os
import subprocess
import sys

PACKAGE = os.path.join(os.path.dirname(os.path.dirname(os.path.abspath(__file__))),
                       "shadowcarve")


def _modules():
    for folder, _, files in os.walk(PACKAGE):
        for name in files:
            if name.endswith(".py"):
                path = os.path.join(folder, name)
                with open(path) as fh:
                    yield path, ast.parse(fh.read())


def _is_kernel(func):
    return any("jit" in ast.unparse(d) for d in func.decorator_list)


def test_no_function_outside_the_kernels_is_over_80_lines():
    long = [(os.path.relpath(p, PACKAGE), f.name, f.end_lineno - f.lineno + 1)
            for p, tree in _modules() for f in ast.walk(tree)
            if isinstance(f, (ast.FunctionDef, ast.AsyncFunctionDef)) and not _is_kernel(f)
            and f.end_lineno - f.lineno + 1 > 80]
    assert long == []


def test_no_private_name_is_imported_across_modules():
    private = [(os.path.relpath(p, PACKAGE), node.module, a.name)
               for p, tree in _modules() for node in ast.walk(tree)
               if isinstance(node, ast.ImportFrom) and node.level > 0
               for a in node.names if a.name.startswith("_") and not a.name.startswith("__")]
    assert private == []


def test_the_cli_is_small():
    # 450 with nine commands; `import` added its option table and one small function
    folder = os.path.join(PACKAGE, "cli")
    lines = sum(len(open(os.path.join(folder, n)).readlines())
                for n in os.listdir(folder) if n.endswith(".py"))
    # nine commands, the parser (did you mean), flag names; carve of several stacks
    assert lines <= 600


def test_the_library_and_its_cli_never_import_the_synthesizer():
    code = ("import sys, shadowcarve, shadowcarve.cli, shadowcarve.pipeline, "
            "shadowcarve.report, shadowcarve.bounds\n"
            "from shadowcarve.cli.parser import build_parser\n"
            "build_parser()\n"
            "print(sorted(m for m in sys.modules if m.split('.')[0] == 'data_synth'))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=os.path.dirname(PACKAGE), check=True).stdout
    assert out.strip() == "[]"


METHOD_MODULES = ("carve", "backproject", "likelihood")


def _imported_modules(path, tree):
    """The shadowcarve modules a file imports (dotted names below the package)."""
    here = os.path.relpath(os.path.dirname(path), os.path.dirname(PACKAGE)).split(os.sep)
    found = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(a.name.split(".", 1)[1] for a in node.names
                         if a.name.startswith("shadowcarve."))
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = here[:len(here) - node.level + 1]
                module = ".".join(base[1:] + ([node.module] if node.module else []))
            elif (node.module or "").startswith("shadowcarve."):
                module = node.module.split(".", 1)[1]
            else:
                continue
            found.add(module)
            found.update(f"{module}.{a.name}".lstrip(".") for a in node.names)
    return found


def test_the_methods_do_not_import_each_other():
    crossing = []
    for path, tree in _modules():
        rel = os.path.relpath(path, PACKAGE)
        own = rel.split(os.sep)[0].removesuffix(".py")
        if own not in METHOD_MODULES:
            continue
        for module in _imported_modules(path, tree):
            top = module.split(".")[0]
            if top in METHOD_MODULES and top != own:
                crossing.append((rel, module))
    assert crossing == []


def test_the_methods_options_are_their_signatures():
    import inspect

    from shadowcarve import auto, backproject, carve, carving, likelihood
    from shadowcarve.cli.parser import build_parser
    from shadowcarve.method import COMMON
    from shadowcarve.pipeline import METHODS

    def keywords(func):
        return {p.name for p in inspect.signature(func).parameters.values()
                if p.default is not p.empty} - set(COMMON)

    expected = {
        "carve": keywords(carve.run) | keywords(carve.carve_stack) | keywords(carving.carve),
        "backproject": keywords(backproject.run) | keywords(backproject.backproject_stack),
        "likelihood": (keywords(likelihood.run) | keywords(likelihood.likelihood_stack)
                       | keywords(carving.carve)),
    }
    expected["auto"] = keywords(auto.run) | expected["carve"] | expected["likelihood"]
    assert {name: set(m.options) for name, m in METHODS.items()} == expected
    assert all(len(set(m.options)) == len(m.options) for m in METHODS.values())
    assert {name: m.run for name, m in METHODS.items()} == {
        "carve": carve.run, "backproject": backproject.run, "likelihood": likelihood.run,
        "auto": auto.run}
    carve_parser = build_parser()._subparsers._group_actions[0].choices["carve"]
    method = next(a for a in carve_parser._actions if a.dest == "method")
    assert list(method.choices) == sorted(n for n, m in METHODS.items()
                                          if m.command == "carve")


def test_the_benchmarks_import_only_the_shared_helpers_and_public_names():
    # run.py runs the sections; a section's script alone goes through _common, never
    # back through run.py; no script takes another's private names
    folder = os.path.join(os.path.dirname(PACKAGE), "benchmarks")
    found = []
    for name in sorted(os.listdir(folder)):
        if not name.endswith(".py"):
            continue
        with open(os.path.join(folder, name)) as fh:
            tree = ast.parse(fh.read())
        for node in ast.walk(tree):
            if isinstance(node, ast.Import):
                found += [(name, a.name) for a in node.names if a.name == "run"]
            elif isinstance(node, ast.ImportFrom) and (node.module or "").startswith(
                    ("bench_", "run")):
                found += [(name, f"{node.module}.{a.name}") for a in node.names
                          if node.module == "run" or a.name.startswith("_")]
    assert found == []
