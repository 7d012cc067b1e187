"""The add-on's module structure (issue 14): sibling imports only at module level, no import cycle, small modules.

Parsed with ``ast`` (no bpy needed): a sibling import is ``from . import x`` / ``from .x import y`` of a module of
``blender_addon/``; one inside a function hides a cycle (or a reach-in) from the import graph.
"""

from __future__ import annotations

import ast
import pathlib

REPO = pathlib.Path(__file__).resolve().parents[2]
ADDON = REPO / "blender_addon"
COMPARISON = ADDON / "comparison"   # render_cmp.py's package: a development tool, left out of the zip
MAX_LINES = 500


def modules(folder: pathlib.Path = ADDON) -> dict[str, ast.Module]:
    return {p.stem: ast.parse(p.read_text(encoding="utf-8"), str(p)) for p in sorted(folder.glob("*.py"))}


def sibling_imports(tree: ast.AST, names) -> list[tuple[str, ast.ImportFrom]]:
    """(sibling module, the import node) of every level-1 relative import in ``tree``."""
    out = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom) and node.level == 1:
            if node.module:   # from .x import y (or from .x.y import z)
                out.append((node.module.split(".")[0], node))
            else:             # from . import x, y
                out.extend((alias.name, node) for alias in node.names if alias.name in names)
    return out


def import_graph(mods: dict[str, ast.Module]) -> dict[str, set[str]]:
    return {name: {dep for dep, _ in sibling_imports(tree, mods)} - {name} for name, tree in mods.items()}


def find_cycle(graph: dict[str, set[str]]) -> list[str] | None:
    """One cycle of ``graph`` as [a, b, ..., a], or None."""
    state: dict[str, int] = {}
    stack: list[str] = []

    def visit(node):
        state[node] = 1
        stack.append(node)
        for dep in sorted(graph.get(node, ())):
            if state.get(dep) == 1:
                return stack[stack.index(dep):] + [dep]
            if dep not in state:
                found = visit(dep)
                if found:
                    return found
        stack.pop()
        state[node] = 2
        return None

    for node in sorted(graph):
        if node not in state:
            found = visit(node)
            if found:
                return found
    return None


def function_level_imports(mods: dict[str, ast.Module]) -> list[str]:
    out = []
    for name, tree in mods.items():
        for fn in ast.walk(tree):
            if isinstance(fn, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                for dep, node in sibling_imports(fn, mods):
                    out.append(f"{name}.py:{node.lineno}: imports {dep} inside {getattr(fn, 'name', 'lambda')}()")
    return sorted(set(out))


def test_the_parser_sees_the_add_on():
    mods = modules()
    assert {"material", "operators", "workflow", "material_common"} <= set(mods)
    graph = import_graph(mods)
    assert "material_common" in graph["material"] and "workflow" in graph["operators"]


def test_no_sibling_import_inside_a_function():
    assert function_level_imports(modules()) == []


def test_sibling_imports_are_acyclic():
    assert find_cycle(import_graph(modules())) is None


def test_material_common_is_a_leaf():
    """The shared material helpers import no other module of the add-on."""
    assert import_graph(modules())["material_common"] == set()


def test_the_checks_catch_what_they_look_for():
    """A function-level import and a cycle, built here, are found (the checks are not vacuous)."""
    mods = {"a": ast.parse("from . import b\n"), "b": ast.parse("def f():\n    from .a import x\n")}
    assert function_level_imports(mods) == ["b.py:2: imports a inside f()"]
    assert find_cycle(import_graph(mods)) == ["a", "b", "a"]


def test_no_module_over_500_lines():
    sizes = {str(p.relative_to(ADDON)): len(p.read_text(encoding="utf-8").splitlines())
             for p in [*ADDON.glob("*.py"), *COMPARISON.glob("*.py")]}
    assert {name: n for name, n in sizes.items() if n > MAX_LINES} == {}


def test_the_comparison_package_follows_the_same_rules():
    mods = modules(COMPARISON)
    assert {"cli", "reference", "scene", "assets", "report"} <= set(mods)
    assert function_level_imports(mods) == []
    assert find_cycle(import_graph(mods)) is None


def comparison_imports(tree: ast.AST, level_of_addon: int) -> list[int]:
    """Lines of ``tree`` that import the comparison package: ``from .comparison ...`` / ``from . import
    comparison`` seen from blender_addon (relative level ``level_of_addon``), or an absolute
    ``...blender_addon.comparison``."""
    lines = []
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            parts = (node.module or "").split(".")
            if node.level == level_of_addon and (parts[0] == "comparison" or not node.module and any(
                    a.name == "comparison" for a in node.names)):
                lines.append(node.lineno)
            elif "blender_addon" in parts and (parts[parts.index("blender_addon") + 1:][:1] == ["comparison"]
                                               or any(a.name == "comparison" for a in node.names)):
                lines.append(node.lineno)
        elif isinstance(node, ast.Import) and any(".blender_addon.comparison" in f".{a.name}" for a in node.names):
            lines.append(node.lineno)
    return lines


def test_nothing_in_the_extension_imports_the_comparison():
    """The extension zip leaves blender_addon/comparison out: no module that ships may import it."""
    shipped = [*ADDON.glob("*.py"), REPO / "__init__.py", *(REPO / "trainer").rglob("*.py"),
               *(REPO / "osl").rglob("*.py")]
    found = []
    for path in shipped:
        level = len(path.relative_to(ADDON).parts) if path.is_relative_to(ADDON) else None
        tree = ast.parse(path.read_text(encoding="utf-8"), str(path))
        found += [f"{path.relative_to(REPO)}:{n}" for n in comparison_imports(tree, level or -1)]
    assert found == []


def test_the_comparison_import_check_is_not_vacuous():
    for text in ("from .comparison import cli\n", "from . import comparison\n",
                 "def f():\n    from .comparison.reference import reference_image\n"):
        assert comparison_imports(ast.parse(text), 1) == [text.count("\n")], text
    assert comparison_imports(ast.parse("from ..blender_addon.comparison import cli\n"), -1) == [1]
    assert comparison_imports(ast.parse("import neural_btf.blender_addon.comparison.cli\n"), -1) == [1]
    assert comparison_imports(ast.parse("from . import material\nfrom ..comparison import x\n"), 1) == []
