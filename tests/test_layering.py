"""Data flows one way: parameters -> geometry/kinematics -> force elements -> equilibrium ->
experiments -> outputs -> cli. A module never imports a higher layer, and the package never
reads the project's ../shared folder at run time."""

import ast
from pathlib import Path

import knee3d

PKG = Path(knee3d.__file__).parent
LAYER = {"errors": 0, "path_parameters": 1, "parameters": 1, "muscle_parameters": 1, "strand_parameters": 1,
         "surfaces": 2, "kinematics": 2, "paths": 2, "path_segments": 2, "wrap_cylinder": 2, "wrap_ellipsoid": 2, "banded": 2,
         "ligaments": 3, "contact": 3, "muscles": 3, "muscle_curves": 3, "patellofemoral": 3, "hill": 3, "trochlea": 3, "patellar_facets": 3, "equilibrium": 4, "isometric": 4, "experiments": 5, "outputs": 6, "cli_common": 7, "cli_view": 8, "cli_sensitivity": 8, "cli": 9,
         "__init__": 10, "__main__": 10}


def _layer(module: str) -> int:
    return LAYER[module.split(".")[0]]


def test_lower_layers_never_import_higher_ones():
    for path in PKG.rglob("*.py"):
        rel = path.relative_to(PKG).with_suffix("")
        parts = rel.parts
        me = _layer(parts[0])
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level > 0:
                base = list(parts[:-1])[: len(parts) - node.level] if node.level > 1 else list(parts[:-1])
                target = ".".join(base + ([node.module] if node.module else []))
                if not target:
                    continue
                assert _layer(target) <= me, f"{rel} imports {target}"


def test_package_does_not_read_shared_folder():
    for path in PKG.rglob("*.py"):
        assert "../shared" not in path.read_text() and "/shared/" not in path.read_text(), path
