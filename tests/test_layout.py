"""The package's layers and which may import which (README, "Code map").

Layers, bottom up: the package root's ``errors`` and ``_env`` (no imports of the package); ``core``
(special functions, ray-light geometry, quadrature, the dual formulation: Dr.Jit only); ``model``
(what the analytic model reads from a Mitsuba scene); ``integrators`` (the plugins); ``reference``
(the float64 quadrature, independent of everything else: numpy and SciPy only); ``tools`` (CLI,
render/compare, bench, fit, animate, io, metrics). A module may import its own layer and the layers
below it, never above; the reference imports nothing of the package. Checked on the source (every
``import``, lazy ones inside functions included), plus: no import circle between modules.
"""
from __future__ import annotations

import ast
from pathlib import Path

PKG = Path(__file__).resolve().parent.parent / "mitsuba_airlight"

#: layer -> the layers it may import (besides itself)
ALLOWED = {
    "root": set(),
    "core": {"root"},
    "model": {"root", "core"},
    "integrators": {"root", "core", "model"},
    "reference": set(),
    "tools": {"root", "core", "model", "integrators", "reference"},
}
#: modules of the package root that other layers may import, and what the root itself may import lazily
ROOT_BASE = {"errors", "_env"}


def module_name(path: Path) -> str:
    rel = path.relative_to(PKG.parent).with_suffix("")
    parts = list(rel.parts)
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def layer(mod: str) -> str:
    parts = mod.split(".")
    if len(parts) == 1 or (len(parts) == 2 and parts[1] in ROOT_BASE | {"__main__"}):
        return "root"
    return parts[1] if parts[1] in ALLOWED else "root"


def imports(path: Path) -> set[str]:
    """Package modules imported by the file (absolute names; ``from . import x`` resolved)."""
    mod = module_name(path)
    pkg = mod if path.name == "__init__.py" else mod.rsplit(".", 1)[0]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out |= {a.name for a in node.names if a.name.startswith("mitsuba_airlight")}
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = pkg.split(".")
                base = base[:len(base) - node.level + 1]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            if not name.startswith("mitsuba_airlight"):
                continue
            for a in node.names:  # `from pkg import module` names a module
                sub = f"{name}.{a.name}"
                out.add(sub if (PKG.parent / sub.replace(".", "/")).with_suffix(".py").exists()
                        or (PKG.parent / sub.replace(".", "/")).is_dir() else name)
    out.discard(mod)
    return out


MODULES = {module_name(p): p for p in PKG.rglob("*.py")}
GRAPH = {m: imports(p) for m, p in MODULES.items()}


def test_the_layers_exist_as_folders_with_a_docstring():
    for name in ("core", "model", "integrators", "reference", "tools"):
        init = PKG / name / "__init__.py"
        assert init.is_file(), init
        doc = ast.get_docstring(ast.parse(init.read_text()))
        assert doc and "import" in doc, f"{init}: the docstring says what the layer holds and may import"


def test_imports_point_down_only():
    bad = []
    for m, deps in GRAPH.items():
        lm = layer(m)
        if lm == "root" and m.split(".")[-1] in ROOT_BASE:
            bad += [(m, d) for d in deps]
            continue
        if lm == "root":   # __init__ (registration) and __main__ reach anything
            continue
        for d in deps:
            ld = layer(d)
            if ld == lm:
                continue
            if ld == "root":
                # the tools may also use the registration (register(), __version__)
                ok = (d.split(".")[-1] in ROOT_BASE and lm != "reference") or lm == "tools"
            else:
                ok = ld in ALLOWED[lm]
            if not ok:
                bad.append((m, d))
    assert not bad, f"imports against the layering (module, imported): {bad}"


def test_no_import_circle():
    cycles = []

    def visit(m, stack):
        for d in GRAPH.get(m, ()):
            if d in stack:
                cycles.append(stack[stack.index(d):] + [d])
            elif d not in done:
                visit(d, stack + [d])
        done.add(m)

    done: set = set()
    for m in GRAPH:
        if m not in done:
            visit(m, [m])
    assert not cycles, f"import circles: {cycles[:3]}"
