"""The package's structure as tests: public names, the layering of docs/design.md, module sizes.

Each module says what it offers in ``__all__`` and offers only what it defines (a name is
imported from the module that owns it). A module imports only from its own layer or below, and
within a layer only from the modules listed before it. A module over ``MAX_LINES`` lines says
in docs/design.md why it is one piece.
"""

from __future__ import annotations

import ast
import importlib
import inspect
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGE = ROOT / "smlib"
DESIGN = ROOT / "docs" / "design.md"
MAX_LINES = 600


def module_files() -> dict[str, Path]:
    """``{dotted name: file}`` of every module of the package (a package's ``__init__`` too)."""
    files = {}
    for path in sorted(PACKAGE.rglob("*.py")):
        parts = path.relative_to(ROOT).with_suffix("").parts
        if parts[-1] == "__main__":
            continue
        files[".".join(parts[:-1] if parts[-1] == "__init__" else parts)] = path
    return files


MODULES = module_files()


def layer_key(dotted: str) -> str:
    """The layering's name of a module: ``smlib.cli.train`` and ``smlib.cli`` are both ``cli``."""
    return dotted.split(".")[1]


def design_section(title: str) -> str:
    text = DESIGN.read_text()
    match = re.search(rf"^## {re.escape(title)}\n(.*?)(?=^## |\Z)", text, re.M | re.S)
    assert match, f"{DESIGN}: no '## {title}' section"
    return match.group(1)


def read_layering() -> dict[str, tuple[int, int, str]]:
    """``{module: (layer number, position in the layer, layer name)}`` from the numbered list
    ``N. **name**: `module`, `module`, ...`` of docs/design.md's Layering section (bottom first)."""
    order = {}
    for line in design_section("Layering").splitlines():
        match = re.match(r"(\d+)\. \*\*(.+?)\*\*: (.+)$", line)
        if match:
            for position, module in enumerate(re.findall(r"`([a-z_]+)`", match.group(3))):
                order[module] = (int(match.group(1)), position, match.group(2))
    return order


def smlib_imports(dotted: str, path: Path) -> list[tuple[int, str, str]]:
    """``(line, imported module's layering name, the import as written)`` for every import of an
    smlib module in ``path``, at any depth (imports inside functions count)."""
    package = dotted if path.name == "__init__.py" else dotted.rsplit(".", 1)[0]
    found = []
    for node in ast.walk(ast.parse(path.read_text(), str(path))):
        if isinstance(node, ast.Import):
            targets = [alias.name for alias in node.names]
            written = "import " + ", ".join(targets)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:  # relative: from the package, up level - 1
                anchor = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(anchor + ([base] if base else []))
            targets = [base] if base != "smlib" else [f"smlib.{alias.name}" for alias in node.names]
            written = f"from {'.' * node.level}{node.module or ''} import " + ", ".join(a.name for a in node.names)
        else:
            continue
        for target in targets:
            parts = target.split(".")
            if parts[0] == "smlib" and len(parts) > 1 and f"smlib.{parts[1]}" in MODULES:
                found.append((node.lineno, parts[1], written))
    return found


# ------------------------------------------------------------------------------------- __all__


@pytest.mark.parametrize("dotted", sorted(MODULES))
def test_all_lists_only_names_the_module_defines(dotted):
    module = importlib.import_module(dotted)
    assert hasattr(module, "__all__"), f"{dotted} has no __all__"
    for name in module.__all__:
        assert hasattr(module, name), f"{dotted}.__all__ names {name!r}, which {dotted} does not define"
        value = getattr(module, name)
        if inspect.isfunction(value) or inspect.isclass(value):
            assert value.__module__ == dotted, (
                f"{dotted}.__all__ re-exports {name!r} from {value.__module__}; import it from there")
    tree = ast.parse(MODULES[dotted].read_text())
    imported = {alias.asname or alias.name for node in tree.body if isinstance(node, (ast.Import, ast.ImportFrom))
                for alias in node.names}
    reexported = sorted(imported & set(module.__all__))
    assert not reexported, f"{dotted}.__all__ re-exports imported names {reexported}; import them from their owner"


# ------------------------------------------------------------------------------------- layering


def test_the_layering_names_every_module_once():
    layering = read_layering()
    assert len(layering) > 10, f"{DESIGN}: the Layering section lists only {sorted(layering)}"
    named = {layer_key(dotted) for dotted in MODULES if dotted != "smlib"}
    assert named - set(layering) == set(), f"modules missing from {DESIGN}'s Layering: {sorted(named - set(layering))}"
    assert set(layering) - named == set(), f"{DESIGN}'s Layering lists no such module: {sorted(set(layering) - named)}"


@pytest.mark.parametrize("dotted", sorted(d for d in MODULES if d != "smlib"))
def test_no_module_imports_from_a_higher_layer(dotted):
    layering = read_layering()
    own = layer_key(dotted)
    if own not in layering:
        pytest.skip(f"{own} is not in the layering (test_the_layering_names_every_module_once fails)")
    for line, imported, written in smlib_imports(dotted, MODULES[dotted]):
        if imported == own or imported not in layering:
            continue
        (mine, my_position, my_layer), (theirs, their_position, their_layer) = layering[own], layering[imported]
        assert theirs < mine or (theirs == mine and their_position < my_position), (
            f"{MODULES[dotted].relative_to(ROOT)}:{line}: `{written}`: {own} (layer {mine}, {my_layer}) imports "
            f"{imported} (layer {theirs}, {their_layer}"
            + (f", listed after {own}" if theirs == mine else "") + ")")


# ------------------------------------------------------------------------------------- sizes


def size_reasons() -> dict[str, str]:
    """``{module: reason}`` from the lines ``- `module`: reason`` of docs/design.md's Module sizes section."""
    return dict(re.findall(r"^- `([a-z_.]+)`: (\S.*)$", design_section("Module sizes"), re.M))


@pytest.mark.parametrize("dotted", sorted(MODULES))
def test_long_modules_say_why(dotted):
    n_lines = len(MODULES[dotted].read_text().splitlines())
    name = dotted.removeprefix("smlib.")
    if n_lines > MAX_LINES:
        assert name in size_reasons(), (
            f"{MODULES[dotted].relative_to(ROOT)} has {n_lines} lines (over {MAX_LINES}) and docs/design.md's "
            f"Module sizes section gives no reason (a line '- `{name}`: why it is one piece')")


def test_size_reasons_name_long_modules_only():
    for name in size_reasons():
        path = MODULES.get(f"smlib.{name}")
        assert path is not None, f"{DESIGN}'s Module sizes section names no module smlib.{name}"
        n_lines = len(path.read_text().splitlines())
        assert n_lines > MAX_LINES, f"{DESIGN} explains the size of {name}, which has {n_lines} lines now"
