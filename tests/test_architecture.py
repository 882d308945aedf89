"""The dependency rules of docs/architecture.md, checked on every import statement (module-level and local)."""
from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
PACKAGES = ("bubblebox_core", "bubblebox_ctrl", "bubblebox_cal")

# layer -> the layers it may import (besides itself); docs/architecture.md, "Dependencies"
ALLOWED = {
    "bubblebox_core": set(),
    "bubblebox_ctrl": {"bubblebox_core"},
    "cal": {"bubblebox_core"},  # bubblebox_cal/__init__.py (lazy public names)
    "cal.main": {"cal.cli"},    # python -m bubblebox_cal
    "cal.geometry": {"bubblebox_core"},
    "cal.io": {"bubblebox_core", "cal.geometry"},
    "cal.analysis": {"bubblebox_core", "cal.geometry", "cal.io"},
    "cal.calibration": {"bubblebox_core", "cal.geometry", "cal.io", "cal.analysis"},
    "cal.bundle": {"bubblebox_core", "cal.geometry", "cal.io", "cal.analysis", "cal.calibration"},
    "cal.reconstruction": {"bubblebox_core", "cal.geometry", "cal.bundle"},
    "cal.simulation": {"bubblebox_core", "cal.geometry", "cal.io", "cal.calibration"},
    "cal.cli": {"bubblebox_core", "cal", "cal.geometry", "cal.io", "cal.analysis", "cal.calibration",
                "cal.bundle", "cal.reconstruction", "cal.simulation"},
}
# third-party packages bubblebox_core may import (stdlib is always allowed); OpenCV only inside the session's
# image read/write functions, where it is imported when used
CORE_THIRD_PARTY = {"numpy"}
CORE_LOCAL_THIRD_PARTY = {"cv2", "tqdm"}  # tqdm: only in progress_bar, on a terminal
# files that run on the box as one program (sent verbatim by deploy): standard library only
STDLIB_ONLY = ("bubblebox_cal/bundle/store.py", "bubblebox_cal/bundle/canonical.py")


def _module_name(path: Path) -> tuple[str, bool]:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    is_pkg = parts[-1] == "__init__"
    return ".".join(parts[:-1] if is_pkg else parts), is_pkg


def _imports(path: Path):
    """(target module, line, is_module_level) of every import in `path`, relative imports resolved."""
    mod, is_pkg = _module_name(path)
    base = mod.split(".") if is_pkg else mod.split(".")[:-1]
    tree = ast.parse(path.read_text(encoding="utf-8"))
    top = {id(n) for n in tree.body}
    for n in ast.walk(tree):
        if isinstance(n, ast.Import):
            for a in n.names:
                yield a.name, n.lineno, id(n) in top
        elif isinstance(n, ast.ImportFrom):
            if n.level:
                target = ".".join(base[:len(base) - n.level + 1] + ([n.module] if n.module else []))
            else:
                target = n.module or ""
            yield target, n.lineno, id(n) in top
            for a in n.names:  # `from pkg import module` imports the module too
                yield f"{target}.{a.name}", n.lineno, id(n) in top


def _layer(module: str) -> str | None:
    parts = module.split(".")
    if parts[0] in ("bubblebox_core", "bubblebox_ctrl"):
        return parts[0]
    if parts[0] != "bubblebox_cal":
        return None
    if len(parts) > 1 and parts[1] == "__main__":
        return "cal.main"
    return f"cal.{parts[1]}" if len(parts) > 1 and f"cal.{parts[1]}" in ALLOWED else "cal"


def _project_files():
    return sorted(p for pkg in PACKAGES for p in (REPO / pkg).rglob("*.py"))


def _existing(module: str) -> bool:
    p = REPO / Path(*module.split("."))
    return p.with_suffix(".py").is_file() or (p / "__init__.py").is_file()


def test_every_import_follows_the_layer_rules():
    bad = []
    for path in _project_files():
        src_layer = _layer(_module_name(path)[0])
        for target, line, _ in _imports(path):
            dst = _layer(target)
            if dst is None or not _existing(target) or dst == src_layer:
                continue
            if dst not in ALLOWED[src_layer]:
                bad.append(f"{path.relative_to(REPO)}:{line}: {src_layer} imports {target} ({dst})")
    assert not bad, "forbidden dependencies:\n" + "\n".join(bad)


def test_core_needs_only_the_standard_library_and_numpy():
    stdlib = set(sys.stdlib_module_names)
    ok = stdlib | CORE_THIRD_PARTY | {"bubblebox_core", "__future__"}
    bad = [f"{p.relative_to(REPO)}:{line}: {t}" for p in (REPO / "bubblebox_core").rglob("*.py")
           for t, line, top in _imports(p)
           if t.split(".")[0] not in (ok if top else ok | CORE_LOCAL_THIRD_PARTY)]
    assert not bad, bad


@pytest.mark.parametrize("rel", STDLIB_ONLY)
def test_box_side_store_is_standard_library_only(rel):
    stdlib = set(sys.stdlib_module_names)
    bad = [(t, line) for t, line, top in _imports(REPO / rel)
           if top and t.split(".")[0] not in stdlib | {"__future__"}]
    # the one project import is guarded (try/except ImportError) and is not module-level code on the box
    assert not bad, bad


def test_no_import_cycles_between_modules():
    """Module-level imports form a DAG (local imports may not be needed to dodge a cycle either: they are
    included, except the guarded ones in the box-side store)."""
    graph: dict[str, set[str]] = {}
    for path in _project_files():
        if str(path.relative_to(REPO)) in STDLIB_ONLY:
            continue
        mod = _module_name(path)[0]
        deps = graph.setdefault(mod, set())
        for target, _, _ in _imports(path):
            if _layer(target) is not None and _existing(target) and target != mod:
                deps.add(target)
    # a package's __init__ importing its own submodules is not a cycle with the submodule's import of a sibling
    seen, stack, cycles = set(), [], []

    def visit(m):
        if m in stack:
            cycles.append(stack[stack.index(m):] + [m])
            return
        if m in seen:
            return
        seen.add(m)
        stack.append(m)
        for d in sorted(graph.get(m, ())):
            if not m.startswith(d + "."):  # importing a parent package is not an edge back into it
                visit(d)
        stack.pop()

    for m in sorted(graph):
        visit(m)
    assert not cycles, "import cycles:\n" + "\n".join(" -> ".join(c) for c in cycles)


def test_packages_import_in_a_fresh_interpreter_without_the_hardware_side():
    """bubblebox_cal never loads bubblebox_ctrl (or pyserial, Aravis) — the box runs without them."""
    code = ("import sys, importlib, pkgutil, bubblebox_cal\n"
            "for i in pkgutil.walk_packages(bubblebox_cal.__path__, 'bubblebox_cal.'):\n"
            "    if not i.name.endswith('__main__'): importlib.import_module(i.name)\n"
            "bad = sorted(m for m in sys.modules if m.split('.')[0] in ('bubblebox_ctrl', 'serial', 'gi'))\n"
            "print(bad); sys.exit(1 if bad else 0)")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=300, cwd=REPO)
    assert r.returncode == 0, r.stdout + r.stderr


def test_every_package_states_its_public_surface():
    """Each package's __init__ says what it holds (docstring); those that export names list them in __all__."""
    missing = []
    for init in sorted(p for pkg in PACKAGES for p in (REPO / pkg).rglob("__init__.py")):
        tree = ast.parse(init.read_text(encoding="utf-8"))
        if ast.get_docstring(tree) is None:
            missing.append(f"{init.relative_to(REPO)}: no docstring")
        exports = [n for n in tree.body if isinstance(n, (ast.ImportFrom, ast.FunctionDef, ast.ClassDef))
                   and not (isinstance(n, ast.ImportFrom) and n.module == "__future__")]
        has_all = any(isinstance(n, ast.Assign) and any(getattr(t, "id", "") == "__all__" for t in n.targets)
                      for n in tree.body)
        if exports and not has_all:
            missing.append(f"{init.relative_to(REPO)}: exports names without __all__")
    assert not missing, missing
