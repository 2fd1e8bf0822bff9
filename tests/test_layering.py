"""Imports go one way: algorithms never import USD readers, the renderer or the stages.

Each subpackage has a layer; a module may import from its own layer and the layers below it,
never above (lazy imports inside functions count: they are dependencies all the same; imports
under ``if TYPE_CHECKING:`` are annotations only and do not). The layers, bottom to top:

0. ``errors``, ``atomic``, ``run_lock``: what every module may use;
1. ``io`` (image files and colour), ``optics`` (camera, mirror sphere, Alhazen, lat-long maps);
2. ``scene`` (the capture's triangles, ray casting);
3. ``calibration`` (the probe's pose, paper 4.1-4.2), ``radiance`` (lat-long registration and
   back-projection, 4.3-4.5);
4. ``reflectance`` (the radiance field, refinement, estimation patches, coherence, 5.1-5.2);
5. ``sky`` (the unseen sky fitted to the surfaces, 5.2.1);
6. ``usd``: reading and authoring the layers (the capture, the stages' outputs);
7. ``render``: the USD -> Mitsuba bridge and relit renders;
8. ``stages``: one module per processing stage; ``progress``: how they show counted work (a bar
   on a terminal, plain lines elsewhere);
9. ``pipeline``: runs the stages;
10. ``samplegen`` (synthetic captures, built by running the pipeline), ``cli`` (the console).

Layers 1-5 are pure numpy / Embree: arrays in, arrays out, no USD.
"""

from __future__ import annotations

import ast
from pathlib import Path

PACKAGE = Path(__file__).resolve().parents[1] / "usdrelight"
LAYERS = {
    "errors": 0, "atomic": 0, "run_lock": 0,
    "io": 1, "optics": 1,
    "scene": 2,
    "calibration": 3, "radiance": 3,
    "reflectance": 4,
    "sky": 5,
    "usd": 6,
    "render": 7,
    "stages": 8, "progress": 8,
    "pipeline": 9,
    "samplegen": 10, "cli": 10,
}


def _unit(module: str) -> str | None:
    """The layer key of a dotted module name inside the package (None: outside, or the package)."""
    parts = module.split(".")
    if parts[0] != "usdrelight" or len(parts) < 2:
        return None
    return parts[1]


def _type_checking_lines(tree: ast.AST) -> set[int]:
    lines = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and "TYPE_CHECKING" in ast.unparse(node.test):
            for child in node.body:
                lines.update(range(child.lineno, (child.end_lineno or child.lineno) + 1))
    return lines


def _imports(path: Path):
    """(line, imported unit) of every package import in ``path``, lazy ones included."""
    tree = ast.parse(path.read_text())
    skip = _type_checking_lines(tree)
    for node in ast.walk(tree):
        if getattr(node, "lineno", None) in skip:
            continue
        if isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            if node.module == "usdrelight":
                for alias in node.names:
                    yield node.lineno, alias.name
            elif _unit(node.module):
                yield node.lineno, _unit(node.module)
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if _unit(alias.name):
                    yield node.lineno, _unit(alias.name)


def test_every_subpackage_and_top_level_module_has_a_layer():
    units = {p.stem for p in PACKAGE.glob("*.py") if p.stem != "__init__"} | \
        {p.name for p in PACKAGE.iterdir() if p.is_dir() and (p / "__init__.py").exists()}
    assert units == set(LAYERS), "give each new subpackage a layer in this test (and in its docstring)"


def test_imports_go_one_way():
    upward = []
    for path in sorted(PACKAGE.rglob("*.py")):
        relative = path.relative_to(PACKAGE)
        own = relative.parts[0].removesuffix(".py")
        if own == "__init__":  # the package's own __init__ re-exports the front door
            continue
        for line, unit in _imports(path):
            if unit in LAYERS and LAYERS[unit] > LAYERS[own]:
                upward.append(f"{relative}:{line} imports {unit} (layer {LAYERS[unit]}) from layer {LAYERS[own]}")
    assert not upward, "\n".join(upward)


def test_the_check_sees_an_upward_import(tmp_path):
    """The scan is not vacuous: a lazy upward import inside a function is found."""
    module = tmp_path / "probe.py"
    module.write_text("def f():\n    from usdrelight.render import bridge\n    return bridge\n")
    assert list(_imports(module)) == [(2, "render")]
