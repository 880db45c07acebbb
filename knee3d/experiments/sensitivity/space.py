"""A parameter space as data: a TOML file naming model parameters by path, with bounds and a
distribution for each.

Format (``knee3d/data/sensitivity-*.toml`` are examples)::

    [space]
    name = "ligaments-contact"            # optional
    description = "..."                   # optional

    [[parameters]]
    path = "ligaments.*.stiffness"        # '*': one parameter per bundle (muscle, compartment)
    relative = [0.7, 1.3]                 # bounds as factors of the nominal value

    [[parameters]]
    path = "ligaments.*.reference_strain"
    offset = [-0.02, 0.02]                # bounds as offsets from the nominal value (its unit)

    [[parameters]]
    name = "cartilage_modulus"            # optional label (default: the path)
    paths = ["contact.medial.youngs_modulus", "contact.lateral.youngs_modulus"]  # tied: one variable
    relative = [0.5, 2.0]
    distribution = "loguniform"           # uniform (default) | loguniform | normal

    [[parameters]]
    path = "muscles.VLAT.max_isometric_force"
    bounds = [1500.0, 2500.0]             # absolute bounds (the parameter's SI unit)
    distribution = "normal"               # truncated at the bounds; mean (default: nominal), sd
    sd = 200.0                            # in the bounds' unit (a factor for relative, ...)

Each parameter is one variable x in the unit of its bounds (a factor, an offset or an absolute
value); its model values are x * nominal (relative), nominal + x (offset) or x (absolute) for each
of its paths. Sampling happens in the unit hypercube u in [0, 1]^D (what SALib sees) and x is the
distribution's quantile function at u: x = lo + u (hi - lo) (uniform), exp(log lo + u log(hi/lo))
(loguniform), the normal's quantile truncated to [lo, hi] (normal).

Validation names the entry: an unknown key or path, a path that is not a scalar, bounds that are
not finite or not increasing, a distribution the bounds do not allow, a path given twice, and
bounds whose model values the model itself rejects (e.g. a negative stiffness).
"""

from __future__ import annotations

import hashlib
import json
import math
from dataclasses import dataclass
from importlib import resources
from pathlib import Path

import numpy as np

from ...errors import ParameterError
from ...toml_io import read_toml
from .model import ModelParameters

MODES = ("relative", "offset", "bounds")
DISTRIBUTIONS = ("uniform", "loguniform", "normal")
_KEYS = {"name", "path", "paths", "tie", "relative", "offset", "bounds", "distribution", "mean", "sd"}


@dataclass(frozen=True)
class SpaceParameter:
    """One sampled variable x (in the unit of its bounds) driving one or more model paths."""

    name: str
    paths: tuple[str, ...]
    nominal: tuple[float, ...]  # the model's value at each path
    mode: str  # relative | offset | bounds (absolute)
    lower: float
    upper: float
    distribution: str = "uniform"
    mean: float | None = None
    sd: float | None = None

    @property
    def nominal_x(self) -> float:
        """x of the nominal model: 1 (relative), 0 (offset), the nominal value (absolute)."""
        return {"relative": 1.0, "offset": 0.0}.get(self.mode, self.nominal[0])

    @property
    def dx_dlog(self) -> float:
        """dx / d lambda for p = p0 (1 + lambda) on every path: turns dy/dx into the elasticity's
        numerator (1 for a factor, the nominal value for offsets and absolute values)."""
        return 1.0 if self.mode == "relative" else self.nominal[0]

    def quantile(self, u):
        """x at unit-cube coordinate(s) u in [0, 1]."""
        u = np.asarray(u, float)
        lo, hi = self.lower, self.upper
        if self.distribution == "uniform":
            return lo + u * (hi - lo)
        if self.distribution == "loguniform":
            return np.exp(math.log(lo) + u * (math.log(hi) - math.log(lo)))
        from scipy.stats import truncnorm
        a, b = (lo - self.mean) / self.sd, (hi - self.mean) / self.sd
        return np.clip(truncnorm.ppf(u, a, b, loc=self.mean, scale=self.sd), lo, hi)

    def model_values(self, x: float) -> dict:
        """{path: model value} at x."""
        if self.mode == "relative":
            return {p: x * v for p, v in zip(self.paths, self.nominal)}
        if self.mode == "offset":
            return {p: v + x for p, v in zip(self.paths, self.nominal)}
        return {p: float(x) for p in self.paths}

    def canonical(self) -> dict:
        return {"name": self.name, "paths": list(self.paths), "nominal": list(self.nominal), "mode": self.mode,
                "lower": self.lower, "upper": self.upper, "distribution": self.distribution,
                "mean": self.mean, "sd": self.sd}


@dataclass(frozen=True)
class ParameterSpace:
    parameters: tuple[SpaceParameter, ...]
    name: str = ""
    description: str = ""
    source: str = ""

    @property
    def names(self) -> list[str]:
        return [p.name for p in self.parameters]

    @property
    def dimension(self) -> int:
        return len(self.parameters)

    def salib_problem(self) -> dict:
        """The SALib problem: D variables on the unit interval (the quantile maps are ours)."""
        return {"num_vars": self.dimension, "names": self.names, "bounds": [[0.0, 1.0]] * self.dimension}

    def x_from_unit(self, U) -> np.ndarray:
        """Variables x (n, D) from unit-cube points U (n, D)."""
        U = np.atleast_2d(np.asarray(U, float))
        return np.column_stack([p.quantile(U[:, j]) for j, p in enumerate(self.parameters)])

    def model_values(self, x_row) -> dict:
        """{path: value} for one row of variables."""
        out = {}
        for p, x in zip(self.parameters, x_row):
            out.update(p.model_values(float(x)))
        return out

    def nominal_x(self) -> np.ndarray:
        return np.array([p.nominal_x for p in self.parameters])

    def canonical(self) -> list:
        return [p.canonical() for p in self.parameters]

    def digest(self) -> str:
        return hashlib.sha256(json.dumps(self.canonical(), sort_keys=True).encode()).hexdigest()


# ----------------------------------------------------------------------------------------------

def packaged_space_names() -> list[str]:
    folder = resources.files("knee3d") / "data"
    return sorted(p.name[len("sensitivity-"):-len(".toml")] for p in folder.iterdir()
                  if p.name.startswith("sensitivity-") and p.name.endswith(".toml"))


def resolve_space_path(text: str) -> Path:
    """A file, or the name of a packaged space (``knee3d/data/sensitivity-<name>.toml``)."""
    path = Path(text)
    if path.exists():
        return path
    packaged = Path(str(resources.files("knee3d") / "data" / f"sensitivity-{text}.toml"))
    if packaged.exists():
        return packaged
    raise ParameterError(f"{text}: no such space file, nor a packaged space "
                         f"(packaged: {', '.join(packaged_space_names())})")


def load_space(path, model: ModelParameters) -> ParameterSpace:
    """Read and validate a space file against ``model`` (which gives nominal values)."""
    path = resolve_space_path(str(path))
    where = str(path)
    _, raw = read_toml(path, "space file")
    return space_from_dict(raw, model, where)


def space_from_dict(raw: dict, model: ModelParameters, where: str = "<space>") -> ParameterSpace:
    extra = sorted(set(raw) - {"space", "parameters"})
    if extra:
        raise ParameterError(f"{where}: unknown top-level key {extra[0]!r} (expected [space] and [[parameters]])")
    head = raw.get("space", {})
    if not isinstance(head, dict) or set(head) - {"name", "description"}:
        raise ParameterError(f"{where}: [space] may hold name and description only")
    entries = raw.get("parameters")
    if not isinstance(entries, list) or not entries:
        raise ParameterError(f"{where}: no [[parameters]] entries")
    params, seen = [], {}
    for i, e in enumerate(entries):
        for p in _entry(e, i, model, where):
            for path in p.paths:
                if path in seen:
                    raise ParameterError(f"{where}: parameters[{i}]: {path} already varied by parameters[{seen[path]}]")
                seen[path] = i
            if p.name in [q.name for q in params]:
                raise ParameterError(f"{where}: parameters[{i}]: name {p.name!r} used twice")
            params.append(p)
    return ParameterSpace(tuple(params), str(head.get("name", "")), str(head.get("description", "")), where)


def _expand(pattern: str, model: ModelParameters, err) -> list[str]:
    parts = pattern.split(".")
    out = [[]]
    for k, part in enumerate(parts):
        if part == "*":
            if k == 0:
                raise err(f"{pattern}: '*' cannot be the first part")
            new = []
            for pre in out:
                try:
                    names = model.children(".".join(pre))
                except ParameterError as exc:
                    raise err(str(exc)) from None
                new += [pre + [n] for n in names]
            out = new
        else:
            out = [pre + [part] for pre in out]
    return [".".join(p) for p in out]


def _number(v, err, what):
    if isinstance(v, bool) or not isinstance(v, (int, float)) or not math.isfinite(float(v)):
        raise err(f"{what} must be a finite number, got {v!r}")
    return float(v)


def _entry(e, i, model, where):
    def err(msg):
        return ParameterError(f"{where}: parameters[{i}]: {msg}")

    if not isinstance(e, dict):
        raise err("must be a table")
    unknown = sorted(set(e) - _KEYS)
    if unknown:
        raise err(f"unknown key {unknown[0]!r}; valid keys: {', '.join(sorted(_KEYS))}")
    if ("path" in e) == ("paths" in e):
        raise err("give exactly one of path (a string, '*' allowed) or paths (a list, tied)")
    modes = [m for m in MODES if m in e]
    if len(modes) != 1:
        raise err("give exactly one of relative = [lo, hi] (factors), offset = [lo, hi] or bounds = [lo, hi]")
    mode = modes[0]
    b = e[mode]
    if not isinstance(b, list) or len(b) != 2:
        raise err(f"{mode} must be a list [lo, hi], got {b!r}")
    lo, hi = (_number(v, err, f"{mode} bound") for v in b)
    if not lo < hi:
        raise err(f"{mode} = [{lo:g}, {hi:g}]: need lo < hi")
    if mode == "relative" and lo <= 0:
        raise err(f"relative = [{lo:g}, {hi:g}]: factors must be positive")
    dist = e.get("distribution", "uniform")
    if dist not in DISTRIBUTIONS:
        raise err(f"distribution {dist!r}; valid: {', '.join(DISTRIBUTIONS)}")
    if dist == "loguniform" and lo <= 0:
        raise err(f"loguniform needs positive bounds, got {mode} = [{lo:g}, {hi:g}]")
    if dist != "normal" and ("mean" in e or "sd" in e):
        raise err("mean and sd belong to distribution = \"normal\"")
    if "path" in e:
        if not isinstance(e["path"], str):
            raise err(f"path must be a string, got {e['path']!r}")
        groups = [[p] for p in _expand(e["path"], model, err)]
        tie = e.get("tie", False)
        if not isinstance(tie, bool):
            raise err("tie must be true or false")
        if tie:
            groups = [[g[0] for g in groups]]
        label = e.get("name")
        if label is not None and len(groups) > 1:
            raise err("name labels one parameter: use it with paths = [...] or tie = true")
    else:
        if "tie" in e:
            raise err("tie applies to a '*' path; paths = [...] is always tied")
        if not isinstance(e["paths"], list) or not e["paths"] or not all(isinstance(p, str) for p in e["paths"]):
            raise err("paths must be a non-empty list of strings")
        groups = [[q for p in e["paths"] for q in _expand(p, model, err)]]
        label = e.get("name")
    out = []
    for g in groups:
        nominal = []
        for p in g:
            try:
                v = model.get_value(p)
            except ParameterError as exc:
                raise err(str(exc)) from None
            if isinstance(v, tuple):
                raise err(f"{p} is a {len(v)}-vector; sensitivity parameters are scalars")
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise err(f"{p} is not a number ({v!r})")
            nominal.append(float(v))
        if mode == "relative" and any(v == 0 for v in nominal):
            raise err(f"{g[nominal.index(0.0)]} has nominal value 0: relative bounds need a nonzero nominal; "
                      "use offset or bounds")
        if mode != "relative" and len(set(nominal)) > 1:
            raise err(f"tied paths {', '.join(g)} have different nominal values {nominal}: "
                      "tie them with relative bounds")
        name = label if label is not None else (g[0] if len(g) == 1 else e.get("path") or "+".join(g))
        if not isinstance(name, str) or not name:
            raise err("name must be a non-empty string")
        x0 = {"relative": 1.0, "offset": 0.0}.get(mode, nominal[0])
        mean = sd = None
        if dist == "normal":
            mean = _number(e.get("mean", x0), err, "mean")
            if "sd" not in e:
                raise err("distribution = \"normal\" needs sd (in the unit of the bounds)")
            sd = _number(e["sd"], err, "sd")
            if sd <= 0:
                raise err(f"sd must be positive, got {sd:g}")
            if not lo <= mean <= hi:
                raise err(f"mean {mean:g} lies outside {mode} = [{lo:g}, {hi:g}]")
        p = SpaceParameter(name, tuple(g), tuple(nominal), mode, lo, hi, dist, mean, sd)
        for side, x in (("lower", lo), ("upper", hi)):
            try:
                model.with_values(p.model_values(x))
            except ParameterError as exc:
                raise err(f"{p.name}: the {side} bound ({mode} {x:g}) gives an invalid model: {exc}") from None
        out.append(p)
    return out
