"""Imports run one way: every module of twin imports only its own package or the layers below it.

The layers, bottom to top, follow the data flow of the README (spec -> world -> tactile -> backend ->
controller loop -> trial file -> dataset -> model); rendering reads trial files only. Every import is
read with ``ast``, those inside functions too, so a lazy import cannot hide an upward arrow.

Entry points sit above every layer and may import anything: the command line (``twin.cli``, each
package's ``cli`` module, ``twin.__main__``), the benchmark sections (``twin.bench`` and each package's
``bench`` module, which time whole pipelines) and the ``if __name__ == "__main__":`` block of a module.
No module of a layer may import an entry point.

PyBullet is imported only by the world (``twin.sim``), the contact field and its test scenes
(``twin.tactile``), the sim backend (``twin.backends.sim``) and the renderer's scene
(``twin.render.scene``); a controller never imports it.
"""
from __future__ import annotations

import ast
from pathlib import Path

import twin

ROOT = Path(twin.__file__).resolve().parent

# Bottom to top; a module may import its own layer and the ones before it.
LAYERS: tuple[tuple[str, ...], ...] = (
    ("twin", "twin.stdio"),        # the package root (version, quiet PyBullet import) and fd redirects
    ("twin.config",),              # TOML dataclass configs, atomic writes
    ("twin.assets",),              # the shipped data folders
    ("twin.core",),                # contracts: sizes, Observation, PrivilegedState, poses, the trial file
    ("twin.hand",),                # HandSpec, kinematics
    ("twin.sim",),                 # the PyBullet world
    ("twin.tactile",),             # contact field, transducer, xela frames
    ("twin.backends",),            # sim, replay, real
    ("twin.control",),             # controllers, run loop, evaluator
    ("twin.data",),                # datasets, exporters, importers
    ("twin.learn",),               # model, training, policy
    ("twin.orchestrate",),         # trial tasks, plans, collection, campaigns
    ("twin.render",),              # video from trial files
)
ENTRY_MODULES = {"twin.cli", "twin.bench", "twin.__main__"}
ENTRY_LEAVES = {"cli", "bench"}  # twin.<pkg>.cli, twin.<pkg>.bench
PYBULLET_OK_PACKAGES = ("twin.sim", "twin.tactile")
PYBULLET_OK_MODULES = {"twin.backends.sim", "twin.render.scene"}


def _module_name(path: Path) -> str:
    parts = ("twin",) + path.relative_to(ROOT).with_suffix("").parts
    return ".".join(parts[:-1] if parts[-1] == "__init__" else parts)


def _is_entry(module: str) -> bool:
    return module in ENTRY_MODULES or module.rsplit(".", 1)[-1] in ENTRY_LEAVES


def _layer(module: str) -> int:
    """The index in LAYERS of the longest prefix naming ``module``'s layer."""
    best, best_len = -1, -1
    for i, names in enumerate(LAYERS):
        for n in names:
            if (module == n or module.startswith(n + ".")) and len(n) > best_len and (n != "twin" or module == "twin"):
                best, best_len = i, len(n)
    assert best >= 0, f"{module}: in no layer; add its package to LAYERS"
    return best


def _package(module: str) -> str:
    return ".".join(module.split(".")[:2])


def _is_main_guard(node: ast.AST) -> bool:
    t = node.test if isinstance(node, ast.If) else None
    return (isinstance(t, ast.Compare) and isinstance(t.left, ast.Name) and t.left.id == "__name__"
            and any(isinstance(c, ast.Constant) and c.value == "__main__" for c in t.comparators))


def _imports(path: Path, module: str) -> list[tuple[int, str, bool]]:
    """(line, imported module, inside a ``__main__`` block) for every import in the file."""
    out: list[tuple[int, str, bool]] = []
    package = module if path.name == "__init__.py" else module.rsplit(".", 1)[0]

    def visit(node: ast.AST, in_main: bool) -> None:
        for child in ast.iter_child_nodes(node):
            main = in_main or _is_main_guard(child)
            if isinstance(child, ast.Import):
                out.extend((child.lineno, a.name, main) for a in child.names)
            elif isinstance(child, ast.ImportFrom):
                if child.level:
                    base = package.split(".")[: len(package.split(".")) - child.level + 1]
                    name = ".".join(base + ([child.module] if child.module else []))
                else:
                    name = child.module or ""
                out.append((child.lineno, name, main))
                if name == "twin":  # `from twin import x`: x may be a package
                    out.extend((child.lineno, f"twin.{a.name}", main) for a in child.names
                               if (ROOT / a.name).is_dir() or (ROOT / f"{a.name}.py").is_file())
            visit(child, main)

    visit(ast.parse(path.read_text(encoding="utf-8")), False)
    return out


def _all_imports():
    for path in sorted(ROOT.rglob("*.py")):
        module = _module_name(path)
        for line, name, in_main in _imports(path, module):
            yield path, module, line, name, in_main


def test_every_module_is_in_a_layer():
    for path in ROOT.rglob("*.py"):
        module = _module_name(path)
        if not _is_entry(module):
            _layer(module)


def test_imports_run_downward():
    upward = []
    for path, module, line, name, in_main in _all_imports():
        if not (name == "twin" or name.startswith("twin.")) or _is_entry(module) or in_main:
            continue
        where = f"{path.relative_to(ROOT.parent)}:{line}: {module} imports {name}"
        if _is_entry(name):
            upward.append(where + " (an entry point)")
        elif _package(name) != _package(module) and _layer(name) > _layer(module):
            upward.append(where)
    assert not upward, "imports against the layer order:\n" + "\n".join(upward)


def test_pybullet_only_in_the_simulation_modules():
    found = []
    for path, module, line, name, _ in _all_imports():
        if name.split(".")[0] != "pybullet":
            continue
        if module in PYBULLET_OK_MODULES or any(module == p or module.startswith(p + ".") for p in PYBULLET_OK_PACKAGES):
            continue
        found.append(f"{path.relative_to(ROOT.parent)}:{line}: {module} imports {name}")
    assert not found, "PyBullet imported outside the simulation modules:\n" + "\n".join(found)


def test_the_checker_sees_function_level_and_relative_imports(tmp_path):
    src = tmp_path / "m.py"
    src.write_text("def f():\n    from twin.learn import policy\n\nfrom . import x\n"
                   "if __name__ == '__main__':\n    import twin.cli\n")
    got = _imports(src, "twin.sim.m")
    assert (2, "twin.learn", False) in got and (4, "twin.sim", False) in got and (6, "twin.cli", True) in got
    assert _layer("twin.learn.policy") > _layer("twin.sim.world") > _layer("twin.core.trial")
