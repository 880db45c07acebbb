"""The package's structure, checked from the source (every import counts, function-level ones too).

* Data flows one way: files -> parameters -> geometry/kinematics -> force elements -> equilibrium ->
  experiments -> outputs -> the command line. A module never imports a higher layer (``LAYER``).
* No import cycles among knee3d modules, even between modules of one layer.
* Private names stay private: no module imports an underscore name from another knee3d module
  (``from .x import _y``), and an underscore attribute is reached through ``self``/``cls`` only (``obj._y``
  on another object, or ``module._y``, is a private helper used across modules). The same holds for
  ``docs/scripts``. (``benchmarks/`` may time private kernels and is not checked; tests may test them.)
* The package never reads the project's ../shared folder at run time.
"""

import ast
import functools
from pathlib import Path

import knee3d

PKG = Path(knee3d.__file__).parent
SCRIPTS = PKG.parent / "docs" / "scripts"

# A module may import its own layer and the layers below. A new module needs an entry here: the
# checks below fail naming it until it has one. ("experiments" and "outputs" are whole subpackages.)
LAYER = {
    "errors": 0,
    # reading and checking the TOML data files (one validator for every loader)
    "toml_io": 1,
    # parameters: frozen dataclasses loaded from TOML; the model's range (angles, loads, validity limits)
    "path_parameters": 2, "parameters": 2, "muscle_parameters": 2, "strand_parameters": 2, "limits": 2,
    # geometry and kinematics
    "surfaces": 3, "kinematics": 3, "workspace": 3, "banded": 3, "path_segments": 3, "wrap_cylinder": 3,
    "wrap_ellipsoid": 3, "paths": 3,
    # force elements
    "ligaments": 4, "contact": 4, "muscle_curves": 4, "hill": 4, "muscles": 4, "trochlea": 4,
    "patellar_facets": 4, "patellofemoral": 4,
    # the element contract (model and data, the accumulator) and the knee's elements on it
    "model": 5, "chain": 5, "elements": 5,
    # problems and their solvers
    "problems": 6, "equilibrium": 6, "isometric": 6,
    "experiments": 7,
    "outputs": 8,
    # the one-call Python API (knees, tasks, named results, tables): beside the outputs it writes with
    "api": 8,
    # the command line: its shared vocabulary, the commands with modules of their own, the parser
    "cli_common": 9, "cli_view": 10, "cli_sensitivity": 10, "cli": 11,
    "__init__": 12, "__main__": 12,
}

# Private names used across modules today, all in files the core refactoring (issue 11) owns, as
# (file, private name) pairs. Empty this set as they are fixed: the test fails both for a violation not
# listed here and for a listed one that no longer exists, so the list cannot rot.
KNOWN_VIOLATIONS = {
    # the split of f6b5ed4 (a pure move): kernels of path_segments.py, banded.py, wrap_cylinder.py and wrap_ellipsoid.py ...
    *(("knee3d/paths.py", n) for n in (
        "_ELLIPSOID_SIDES", "_QUADRANTS", "_band_back_cols", "_band_cholesky", "_band_forward_cols", "_chart_matrix",
        "_cylinder_kernel", "_dense_hessian", "_ell_derivatives", "_ell_final_into", "_ell_model_into",
        "_ell_warm_batch", "_ellipsoid_cold_start", "_ellipsoid_damped", "_ellipsoid_fallback", "_ellipsoid_newton",
        "_extreme_eigenvalues", "_hessian_factor", "_hessian_solve", "_hits_ellipsoid", "_on_side", "_pairwise_sum",
        "_segment_hits_ellipsoid", "_sherman_morrison_cols", "_side_code", "_side_ok", "_straight",
        "_straight_kernel", "_structured_extreme_eigenvalues")),
    # ... and of banded.py and path_segments.py in the wrap solvers
    ("knee3d/wrap_cylinder.py", "_straight_kernel"),
    *(("knee3d/wrap_ellipsoid.py", n) for n in ("_band_back_cols", "_band_cholesky", "_band_forward_cols",
                                                "_hessian_factor", "_hessian_solve", "_sherman_morrison_cols",
                                                "_straight", "_structured_extreme_eigenvalues")),
}


# ----------------------------------------------------------------------------------------------
# the import graph

def _modules() -> dict:
    """{dotted name: path} of every module of the package (a package is its __init__)."""
    out = {}
    for path in sorted(PKG.rglob("*.py")):
        parts = ["knee3d", *path.relative_to(PKG).with_suffix("").parts]
        if parts[-1] == "__init__":
            parts = parts[:-1]
        out[".".join(parts)] = path
    return out


MODULES = _modules()


def _package_of(name: str) -> list:
    return name.split(".") if MODULES[name].name == "__init__.py" else name.split(".")[:-1]


def _imports(name: str, tree):
    """(line, imported module, imported name or None) of every knee3d import of module ``name`` (None
    for a script), a name that is itself a module counting as that module."""
    for node in ast.walk(tree):
        if isinstance(node, ast.ImportFrom):
            if node.level:
                if name is None:
                    continue
                pkg = _package_of(name)
                base = pkg[: len(pkg) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            if target.split(".")[0] != "knee3d":
                continue
            for alias in node.names:
                sub = f"{target}.{alias.name}"
                yield (node.lineno, sub, None) if sub in MODULES else (node.lineno, target, alias.name)
        elif isinstance(node, ast.Import):
            for alias in node.names:
                if alias.name.split(".")[0] == "knee3d":
                    yield node.lineno, alias.name, None


@functools.cache
def _trees() -> dict:
    return {name: ast.parse(path.read_text()) for name, path in MODULES.items()}


def _layer(module: str) -> int:
    parts = module.split(".")
    key = parts[1] if len(parts) > 1 else "__init__"
    assert key in LAYER, f"knee3d/{key}: no layer; add it to LAYER in tests/test_layering.py"
    return LAYER[key]


def _rel(name: str) -> str:
    return str(MODULES[name].relative_to(PKG.parent))


def test_every_module_has_a_layer():
    missing = sorted({n.split(".")[1] for n in MODULES if "." in n} - set(LAYER))
    assert not missing, f"modules without a layer (add them to LAYER): {missing}"


def test_lower_layers_never_import_higher_ones():
    bad = []
    for name, tree in _trees().items():
        me = _layer(name)
        for line, target, _ in _imports(name, tree):
            if target != "knee3d" and _layer(target) > me:
                bad.append(f"{_rel(name)}:{line} imports {target}")
    assert not bad, "\n".join(bad)


def _cycles(graph: dict) -> list:
    """Strongly connected components of more than one module (or a module importing itself)."""
    index, low, stack, on, out = {}, {}, [], set(), []

    def visit(v):
        index[v] = low[v] = len(index)
        stack.append(v)
        on.add(v)
        for w in graph[v]:
            if w not in index:
                visit(w)
                low[v] = min(low[v], low[w])
            elif w in on:
                low[v] = min(low[v], index[w])
        if low[v] == index[v]:
            comp = []
            while True:
                w = stack.pop()
                on.discard(w)
                comp.append(w)
                if w == v:
                    break
            if len(comp) > 1 or v in graph[v]:
                out.append(sorted(comp))

    for v in sorted(graph):
        if v not in index:
            visit(v)
    return out


def test_cycle_finder_finds_cycles():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]
    assert _cycles({"a": {"a"}, "b": set()}) == [["a"]]
    assert _cycles({"a": {"b"}, "b": set()}) == []


def test_no_import_cycles():
    """Every import counts, at module level or inside a function: a cycle through a function-level
    import is a cycle of the design (the two modules cannot be understood, or layered, apart). The
    implicit import of a parent package (``knee3d`` when importing ``knee3d.x``) does not count."""
    graph = {name: set() for name in MODULES}
    for name, tree in _trees().items():
        graph[name] |= {t for _, t, _ in _imports(name, tree) if t in MODULES and t != "knee3d"}
    cycles = _cycles(graph)
    assert not cycles, "import cycles: " + "; ".join(" <-> ".join(c) for c in cycles)


# ----------------------------------------------------------------------------------------------
# private names

def _is_private(name: str) -> bool:
    return name.startswith("_") and not name.startswith("__")


def _private_definitions(trees) -> set:
    """Underscore names the package defines: functions, classes, module and class attributes and
    attributes assigned through ``self``/``cls``."""
    names = set()
    for tree in trees.values():
        for node in ast.walk(tree):
            if isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.ClassDef)):
                names.add(node.name)
            elif isinstance(node, ast.Name) and isinstance(node.ctx, ast.Store):
                names.add(node.id)
            elif isinstance(node, ast.Attribute) and isinstance(node.ctx, ast.Store):
                names.add(node.attr)
    return {n for n in names if _is_private(n)}


def _through_self(node: ast.Attribute) -> bool:
    v = node.value
    return ((isinstance(v, ast.Name) and v.id in ("self", "cls"))
            or (isinstance(v, ast.Call) and isinstance(v.func, ast.Name) and v.func.id == "super"))


def _private_uses() -> dict:
    """{(file, private name): ["file:line what", ...]} of the private names used across modules, in
    the package and in docs/scripts."""
    trees = _trees()
    private = _private_definitions(trees)
    sources = [(name, _rel(name), tree) for name, tree in trees.items()]
    sources += [(None, str(p.relative_to(PKG.parent)), ast.parse(p.read_text())) for p in sorted(SCRIPTS.glob("*.py"))]
    found = {}
    for name, where, tree in sources:
        for line, target, imported in _imports(name, tree):
            if imported is not None and _is_private(imported):
                found.setdefault((where, imported), []).append(f"{where}:{line} imports {imported} from {target}")
        for node in ast.walk(tree):
            if isinstance(node, ast.Attribute) and node.attr in private and not _through_self(node):
                found.setdefault((where, node.attr), []).append(f"{where}:{node.lineno} uses {ast.unparse(node)}")
    return found


def test_no_private_names_across_modules():
    found = _private_uses()
    new = sorted(line for key, lines in found.items() if key not in KNOWN_VIOLATIONS for line in lines)
    assert not new, ("private names used across modules (make them public, or reach them through a public "
                     "method):\n" + "\n".join(new))


def test_known_violations_still_exist():
    """A fixed violation leaves KNOWN_VIOLATIONS, so that the list holds only what remains to fix."""
    gone = sorted(KNOWN_VIOLATIONS - set(_private_uses()))
    assert not gone, f"fixed (no longer used across modules): remove {gone} from KNOWN_VIOLATIONS"


def test_package_does_not_read_shared_folder():
    for path in PKG.rglob("*.py"):
        assert "../shared" not in path.read_text() and "/shared/" not in path.read_text(), path
