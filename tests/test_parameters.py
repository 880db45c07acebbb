import dataclasses
import math
import re

import pytest

from knee3d.errors import ParameterError
from knee3d.parameters import (LIGAMENT_NAMES, base_parameter_path, default_parameter_path, load_parameters,
                               to_toml)


def _write(tmp_path, text):
    p = tmp_path / "knee.toml"
    p.write_text(text)
    return p


def _edit(pattern, repl, path=None, count=1):
    text = (path or base_parameter_path()).read_text()
    new, n = re.subn(pattern, repl, text, count=count, flags=re.M)
    assert n == count, pattern
    return new


def test_default_and_base_load_with_all_bundles():
    for path in (default_parameter_path(), base_parameter_path()):
        p = load_parameters(path)
        assert p.ligament_names == LIGAMENT_NAMES
        assert set(p.contact) == {"medial", "lateral"}
        # every ligament number carries its source
        for lig in p.ligaments:
            assert p.source_of(f"ligaments.{lig.name}.stiffness")
            assert p.source_of(f"ligaments.{lig.name}.reference_strain")


def test_default_is_the_calibration_output():
    text = default_parameter_path().read_text()
    assert "OUTPUT of `knee3d calibrate-ligaments`" in text


def test_parameters_are_frozen_and_perturbed_by_copy(params):
    with pytest.raises(dataclasses.FrozenInstanceError):
        params.ligaments[0].stiffness = 1.0
    new = params.with_value("ligaments.aAC.stiffness", 6000.0)
    assert new.ligament("aAC").stiffness == 6000.0
    assert params.ligament("aAC").stiffness != 6000.0
    assert new.ligament("pAC") == params.ligament("pAC")
    new2 = params.with_value("contact.medial.youngs_modulus", 7e6)
    assert new2.contact["medial"].youngs_modulus == 7e6 and params.contact["medial"].youngs_modulus == 5e6
    new3 = params.with_value("plateaus.lateral.posterior_slope_deg", 5.0)
    assert math.isclose(new3.plateaus["lateral"].posterior_slope, math.radians(5.0))
    assert math.isclose(new3.get_value("plateaus.lateral.posterior_slope_deg"), 5.0)


def test_bad_paths_list_valid_names(params):
    with pytest.raises(KeyError, match="valid names: aAC"):
        params.get_value("ligaments.ACL.stiffness")
    with pytest.raises(KeyError, match="valid: name, stiffness"):
        params.with_value("ligaments.aAC.stifness", 1.0)


def test_perturbation_is_validated(params):
    with pytest.raises(ParameterError, match="ligaments.aAC.stiffness"):
        params.with_value("ligaments.aAC.stiffness", -10.0)
    with pytest.raises(ParameterError, match="ligaments.pPC.stiffness"):
        params.with_values({"ligaments.aAC.stiffness": 6000.0, "ligaments.pPC.stiffness": -1.0})


def test_with_values_equals_successive_with_value(params):
    values = {"ligaments.aAC.stiffness": 6000.0, "ligaments.aAC.reference_strain": 0.01,
              "contact.lateral.youngs_modulus": 6e6, "plateaus.medial.posterior_slope_deg": 6.0}
    one = params.with_values(values)
    many = params
    for path, v in values.items():
        many = many.with_value(path, v)
    assert one == many and one != params


def test_round_trip(tmp_path, params):
    p = _write(tmp_path, to_toml(params))
    again = load_parameters(p)
    assert again == params
    assert again.source_of("ligaments.LCL.stiffness") == params.source_of("ligaments.LCL.stiffness")


@pytest.mark.parametrize("pattern, repl, field", [
    (r"^stiffness = [0-9.e+-]+", "stiffness = -4920.0", "ligaments.aAC.stiffness"),
    (r"^reference_strain = [0-9.e+-]+", "reference_strain = nan", "ligaments.aAC.reference_strain"),
    (r"^youngs_modulus = 5000000.0", "youngs_modulus = 0.0", "contact.medial.youngs_modulus"),
    (r"^poissons_ratio = 0.45", "poissons_ratio = 0.5", "contact.medial.poissons_ratio"),
    (r"^layer_law = \"blankevoort1991\"", "layer_law = \"hertz\"", "contact.medial.layer_law"),
    (r"^femur_point_m = \[[^]]*\]", "femur_point_m = [-0.02, 2.21, 4.04]", "ligaments.aAC.femur_point_m"),
    (r"^femur_point_m = ", "femur_point_mm = ", "ligaments.aAC.femur_point_m"),
    (r"^tibia_point_m = \[([^,]*), ([^,]*), [^]]*\]", r"tibia_point_m = [\1, \2]", "ligaments.aAC.tibia_point_m"),
    (r"^wrap = \"Med_Lig_r\"", "wrap = \"Med_Lig\"", "ligaments.aMC.wrap"),
    (r"^quadrant = \"-z\"", "quadrant = \"-w\"", "wrap_objects.Med_Lig_r.quadrant"),
    (r"^radius = 0.018", "radius = -0.018", "wrap_objects.Capsule_r.radius"),
    (r"^mass_kg = .*$", "mass_kg = \"heavy\"", "shank.mass_kg"),
    (r"^transition_strain = 0.06", "transition_strain = 0.06\nfoo = 1", "ligament_law.foo"),
])
def test_bad_file_names_field_and_file(tmp_path, pattern, repl, field):
    p = _write(tmp_path, _edit(pattern, repl))
    with pytest.raises(ParameterError) as exc:
        load_parameters(p)
    msg = str(exc.value)
    assert str(p) in msg
    assert field in msg


def test_a_knee_holds_any_set_of_bundles(tmp_path):
    """Kim's 12 are the default, the 13-bundle knee adds the posterolateral corner; a knee with a bundle
    left out loads too (its order is the file's)."""
    text = base_parameter_path().read_text()
    start = text.index("[ligaments.LCL]")
    end = text.index("[ligaments.mCAP]")
    p = load_parameters(_write(tmp_path, text[:start] + text[end:]))
    assert p.ligament_names == tuple(n for n in LIGAMENT_NAMES if n != "LCL")
    # ... and its 11 bundles evaluate (paths, strains, the generalized force's size)
    from knee3d.kinematics import KneeKinematics
    from knee3d.ligaments import LigamentSet
    st = KneeKinematics(p.shank.mass_kg, p.shank.com_m).compute([0.0] * 3 + [0.5] + [0.0] * 8)
    ev = LigamentSet(p).evaluate(st)
    assert ev.lengths.shape == (11,) and ev.path.jacobian.shape == (11, 12) and ev.path.hessian.shape == (11, 12, 12)
    p13 = load_parameters(base_parameter_path().with_name("lenhart2015-base-13.toml"))
    assert p13.ligament_names == LIGAMENT_NAMES + ("PFL",)
    assert load_parameters(_write(tmp_path, to_toml(p13))) == p13


def test_a_knee_needs_a_bundle(tmp_path):
    """An empty [ligaments] table is one error line naming the file and the field."""
    text = base_parameter_path().read_text()
    start = text.index("[ligaments.")
    end = text.index("\n[", text.rindex("[ligaments."))  # the table after the last bundle
    path = _write(tmp_path, text[:start] + "[ligaments]\n" + text[end + 1:])
    with pytest.raises(ParameterError, match=r"ligaments: no bundle") as exc:
        load_parameters(path)
    assert str(path) in str(exc.value) and "\n" not in str(exc.value)


def test_bad_bundle_and_bad_toml(tmp_path):
    p = _write(tmp_path, base_parameter_path().read_text() + "\n[ligaments.ALL]\nstiffness = 1.0\n")
    with pytest.raises(ParameterError, match="ligaments.ALL.reference_strain: missing"):
        load_parameters(p)
    p = _write(tmp_path, base_parameter_path().read_text().replace("[ligaments.LCL]", '[ligaments."L C L"]'))
    with pytest.raises(ParameterError, match="ligaments.L C L: a bundle name is letters"):
        load_parameters(p)
    p = _write(tmp_path, "[ligament_law\n")
    with pytest.raises(ParameterError, match="not valid TOML"):
        load_parameters(p)
    with pytest.raises(ParameterError, match="cannot read"):
        load_parameters(tmp_path / "nope.toml")


# ---------------------------------------------------------------------------------- one validator

def test_one_validator_for_every_loader():
    """TOML is parsed in knee3d/toml_io.py only: every loader reads and checks through it."""
    import ast
    from pathlib import Path

    import knee3d
    pkg = Path(knee3d.__file__).parent
    parsers = []
    for path in pkg.rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module] if isinstance(node, ast.ImportFrom) else [])
            if "tomllib" in names:
                parsers.append(str(path.relative_to(pkg)))
    assert parsers == ["toml_io.py"]


def test_validator_messages_name_file_and_field():
    from knee3d.toml_io import TomlTable, check_keys, check_number, check_vector
    cases = [
        (lambda: check_number("x", "f.toml", "a.b"), "f.toml: a.b: must be a number, got 'x'"),
        (lambda: check_number(True, "f.toml", "a.b"), "f.toml: a.b: must be a number, got True"),
        (lambda: check_number(float("inf"), "f.toml", "a.b"), "f.toml: a.b: must be finite, got inf"),
        (lambda: check_number(0, "f.toml", "a.b", positive=True), "f.toml: a.b: must be > 0, got 0.0"),
        (lambda: check_number(-1, None, "a.b", nonneg=True), "a.b: must be >= 0, got -1.0"),
        (lambda: check_vector([1, 2], "f.toml", "a.v"), "f.toml: a.v: must be a list of 3 numbers, got [1, 2]"),
        (lambda: check_vector([1, "2", 3], "f.toml", "a.v"), "f.toml: a.v[1]: must be a number, got '2'"),
        (lambda: check_keys({"x": 1, "y": 2}, {"x"}, {"x"}, "f.toml", "t"),
         "f.toml: t: unknown key(s) ['y']; allowed: ['x']"),
        (lambda: check_keys({}, {"x"}, {"x"}, "f.toml", "t"), "f.toml: t: missing key(s) ['x']"),
        (lambda: TomlTable({}, "t", "f.toml").number("k"), "f.toml: t.k: missing"),
        (lambda: TomlTable({}, "", "f.toml").table("k"), "f.toml: k: missing table"),
        (lambda: TomlTable({"k": [1.0]}, "t", "f.toml").vector("k", 2), "f.toml: t.k: must be a list of 2 numbers"),
        (lambda: TomlTable({"k": "z"}, "t", "f.toml").choice("k", ("a", "b")), "f.toml: t.k: must be one of a, b, got 'z'"),
        (lambda: TomlTable({"length_mm": 1.0}, "t", "f.toml").done(),
         "f.toml: t.length_mm: unknown key (units are fixed by the key name: SI, angles in _deg)"),
    ]
    for call, message in cases:
        with pytest.raises(ParameterError) as exc:
            call()
        assert str(exc.value).startswith(message), (str(exc.value), message)
        assert "\n" not in str(exc.value)
    t = TomlTable({"k": 2}, "t", "f.toml")
    assert t.number("k", positive=True) == 2.0 and t.number("d", default=1) == 1.0 and not t.raw
    t.done()


# ---------------------------------------------------------------------------------- muscle groups

# Modules that still spell out a muscle group of their own: the core refactoring (issue 11) switches
# them to knee3d.muscle_parameters (EXTENSORS, FLEXORS). Empty this set as they switch; the test fails
# for a copy not listed here and for a listed module that no longer holds one.
KNOWN_GROUP_COPIES: set = set()


def test_muscle_groups_partition_the_muscles():
    from knee3d.experiments.muscle_calibration import FORCE_GROUPS
    from knee3d.muscle_parameters import ANGLE_DEPENDENT, EXTENSORS, FLEXORS, MUSCLE_GROUPS, MUSCLE_NAMES
    members = [m for group in MUSCLE_GROUPS.values() for m in group]
    assert sorted(members) == sorted(MUSCLE_NAMES)  # every muscle in exactly one group
    assert (EXTENSORS, FLEXORS, ANGLE_DEPENDENT) == tuple(MUSCLE_GROUPS[g] for g in ("extensors", "flexors",
                                                                                    "angle_dependent"))
    assert EXTENSORS == ("RF", "VMED", "VINT", "VLAT") and ANGLE_DEPENDENT == ("TFL",)
    # the calibration scales the extensors' forces and the flexors' with TFL's
    assert FORCE_GROUPS == {"extensors": EXTENSORS, "flexors": FLEXORS + ANGLE_DEPENDENT}


def test_muscle_groups_are_defined_once():
    """No module but muscle_parameters lists muscles by name (a literal of two or more muscle names)."""
    import ast
    from pathlib import Path

    import knee3d
    from knee3d.muscle_parameters import MUSCLE_NAMES
    pkg = Path(knee3d.__file__).parent
    copies = {}
    for path in sorted(pkg.rglob("*.py")):
        rel = path.relative_to(pkg).as_posix()
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, (ast.Tuple, ast.List, ast.Set)) and len(node.elts) >= 2 and all(
                    isinstance(e, ast.Constant) and e.value in MUSCLE_NAMES for e in node.elts):
                copies.setdefault(rel, []).append(node.lineno)
    copies.pop("muscle_parameters.py")
    new = {k: v for k, v in copies.items() if k not in KNOWN_GROUP_COPIES}
    assert not new, f"muscle groups spelled out again (import them from knee3d.muscle_parameters): {new}"
    gone = sorted(KNOWN_GROUP_COPIES - set(copies))
    assert not gone, f"switched to muscle_parameters: remove {gone} from KNOWN_GROUP_COPIES"
