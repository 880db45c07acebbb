"""Fit the patellofemoral geometry of knee3d and write knee3d/data/patellofemoral.toml (dev only).

Sources (Apache-2.0, keep the attribution): Lenhart et al. 2015 knee, OpenSim JAM
(opensim-jam-org/jam-resources, clnsmith/opensim-jam): the femur subchondral bone mesh, the
patella cartilage mesh, the PT / mPFL / lPFL strands of lenhart2015.osim as tabulated in the
project's knee-parameters.json, and the facet plane fits of knee-parameters.md section 4.4.

Usage:  python docs/scripts/fit_patellofemoral.py [--data DIR] [--out FILE]
DIR defaults to the project's shared data folder (../shared/data beside the package checkout).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import trimesh

ROOT = Path(__file__).resolve().parents[2]
DEFAULT_DATA = ROOT.parent / "shared" / "data"
DEFAULT_OUT = ROOT / "knee3d" / "data" / "patellofemoral.toml"

CARTILAGE_M = 0.003  # femoral cartilage: Lenhart 2015 nominal 3 mm (as the condyles in default.toml)
PATELLA_OFFSET_M = np.array([0.053, 0.005, 0.004])  # pf_r default translation, lenhart2015.osim
Z_SPLIT_M = 0.003  # medial | lateral split: groove floor z = +2.6..3.4 mm (knee-parameters.md 4.2)
Z_LIMITS_M = (-0.025, 0.030)  # patella width: cartilage spans z = -17.6 .. 26.2 mm in F at q = 0, plus margin
# track region, fixed in F (independent of the polar axis): angle about F's z axis (the flexion axis), from
# anterior toward distal; the proximal end is cut by the mesh (y < 16.7 mm)
REGION_DEG = (-40.0, 120.0)
MIN_RADIAL_NORMAL = 0.5  # keep faces whose outward normal is within 60 deg of the radial direction (about F's z axis)
MIN_RADIAL_AXIS = 0.2  # an axis is admissible only if every kept face has n . e_rho > this about it (graph condition)
THETA_SCALE_RAD = np.radians(60.0)
Z_SCALE_M = 0.02
EXPONENTS = [(i, d - i) for d in range(5) for i in range(d, -1, -1)]
INTERFACET_DEG = 130.0  # Kim 1998
SUPPORT_BINS = 16


def articular_samples(mesh_path: Path, thickness: float):
    """Face centroids offset by the cartilage thickness along the face normals, face normals, areas."""
    m = trimesh.load(mesh_path)
    c = m.triangles_center + thickness * m.face_normals
    return c, m.face_normals, m.area_faces


def polar(points, normals, axis):
    d = points[:, :2] - axis
    rho = np.hypot(d[:, 0], d[:, 1])
    theta = np.arctan2(-d[:, 1], d[:, 0])
    radial = np.einsum("ij,ij->i", normals[:, :2], d / rho[:, None])
    return theta, points[:, 2], rho, radial


def design(theta, z, t0, z0):
    s, w = (theta - t0) / THETA_SCALE_RAD, (z - z0) / Z_SCALE_M
    return np.stack([s**i * w**j for i, j in EXPONENTS], 1)


def fit_portion(theta, z, rho, area, z0, t0):
    A = design(theta, z, t0, z0)
    sw = np.sqrt(area)
    c, *_ = np.linalg.lstsq(A * sw[:, None], rho * sw, rcond=None)
    res = A @ c - rho
    rms = float(np.sqrt(np.sum(area * res**2) / area.sum()))
    return c, rms, res


def select(points, normals, side):
    """The track region (fixed in F): faces of the anterior/distal femur within the patella's width,
    facing away from the flexion axis, split at the groove floor."""
    theta, z, _, radial = polar(points, normals, np.zeros(2))
    t_lo, t_hi = np.radians(REGION_DEG)
    keep = (theta > t_lo) & (theta < t_hi) & (radial > MIN_RADIAL_NORMAL)
    if side == "medial":
        return keep & (z > Z_LIMITS_M[0]) & (z < Z_SPLIT_M)
    return keep & (z >= Z_SPLIT_M) & (z < Z_LIMITS_M[1])


def fit_grooves(points, normals, area, axis):
    """Fit both portions about ``axis``; None if the kept faces are not a graph about it."""
    theta, z, rho, radial = polar(points, normals, axis)
    out = {}
    for side in ("medial", "lateral"):
        k = select(points, normals, side)
        if radial[k].min() < MIN_RADIAL_AXIS:
            return None
        t0 = float(0.5 * (theta[k].min() + theta[k].max()))
        z0 = float(np.mean(z[k]))
        c, rms, res = fit_portion(theta[k], z[k], rho[k], area[k], z0, t0)
        # support: z extent of the data in theta bins (the rectangle's corners hold no data)
        edges = np.linspace(theta[k].min(), theta[k].max(), SUPPORT_BINS + 1)
        tb, zlo, zhi = [], [], []
        for a0, a1 in zip(edges[:-1], edges[1:]):
            b = k & (theta >= a0) & (theta <= a1)
            tb.append(0.5 * (a0 + a1))
            zlo.append(float(z[b].min()))
            zhi.append(float(z[b].max()))
        out[side] = dict(coefficients=c, rms=rms, support=(tb, zlo, zhi), max_abs=float(np.abs(res).max()),
                         p95=float(np.percentile(np.abs(res), 95)), n=int(k.sum()),
                         theta_range=(float(theta[k].min()), float(theta[k].max())),
                         z_range=(float(z[k].min()), float(z[k].max())), theta_center=t0, z_center=z0)
    return out


def choose_axis(points, normals, area):
    """Axis (x_c, y_c) on a 2 mm grid minimizing the summed area-weighted rms of both portions."""
    best = None
    for xc in np.arange(-0.010, 0.0301, 0.002):
        for yc in np.arange(-0.012, 0.0161, 0.002):
            f = fit_grooves(points, normals, area, np.array([xc, yc]))
            if f is None:
                continue
            score = f["medial"]["rms"] ** 2 + f["lateral"]["rms"] ** 2
            if best is None or score < best[0]:
                best = (score, np.array([xc, yc]), f)
    return best[1], best[2]


def open_facets(data):
    """Facet planes of knee-parameters.md 4.4 (x = a + b y + c z, mm; outward normal -(1, -b, -c)/|.|),
    each rotated by half of (130 - 126.8) deg about the ridge line, away from the other."""
    planes = {"medial": (-16.75, 0.0635, -0.6708), "lateral": (-11.80, 0.0414, 0.3518)}
    n, d = {}, {}
    for side, (a, b, c) in planes.items():
        g = np.array([1.0, -b, -c])
        n[side] = -g / np.linalg.norm(g)  # outward: toward -x of P (the femur)
        d[side] = a * 1e-3 / np.linalg.norm(g)  # plane: -n . x = d  <=>  g.x/|g| = a/|g|
    nm, nl = n["medial"], n["lateral"]
    old = 180.0 - np.degrees(np.arccos(nm @ nl))
    ridge = np.cross(nm, nl)
    ridge /= np.linalg.norm(ridge)
    # a point on the ridge line: solve -n_m.x = d_m, -n_l.x = d_l, ridge.x = ridge.(y-axis point)
    M = np.stack([-nm, -nl, ridge])
    x0 = np.linalg.solve(M, np.array([d["medial"], d["lateral"], 0.0]))
    half = np.radians((INTERFACET_DEG - old) / 2.0)

    def rot(axis, ang):
        K = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        return np.eye(3) + np.sin(ang) * K + (1 - np.cos(ang)) * K @ K

    # rotating the normals toward each other opens the interfacet angle (180 - angle(n_m, n_l))
    sign = 1.0 if (rot(ridge, half) @ nm) @ nl > nm @ nl else -1.0
    new = {"medial": rot(ridge, sign * half) @ nm, "lateral": rot(ridge, -sign * half) @ nl}
    angle = 180.0 - np.degrees(np.arccos(new["medial"] @ new["lateral"]))
    # plane points: facet cartilage centroids (articular side) projected on the opened planes
    pc = trimesh.load(data / "meshes" / "lenhart2015-R-patella-cartilage.stl")
    cen, fn, ar = pc.triangles_center, pc.face_normals, pc.area_faces
    pts = {}
    for side in ("medial", "lateral"):
        dist = -(cen @ n[side]) - d[side]  # signed distance from the original plane (outward +)
        k = (fn @ n[side] > 0.8) & (np.abs(dist) < 0.0015)
        c = (cen[k] * ar[k, None]).sum(0) / ar[k].sum()
        pts[side] = c - ((c - x0) @ new[side]) * new[side]
    return dict(old_angle=old, angle=angle, normals=new, points=pts, ridge_point=x0, ridge_direction=ridge,
                areas={s: float(ar[(fn @ n[s] > 0.8)].sum()) for s in n})


def strands(data):
    kp = json.loads((data / "knee-parameters.json").read_text())["ligaments_lenhart2015_strands"]["strands"]
    return kp


def ligament_and_stabilizers(data):
    st = strands(data)
    pt = [s for s in st if s["name"].startswith("PT")]
    assert all(s["p1_body"] == "patella_r" and s["p2_body"] == "tibia_proximal_r" for s in pt)
    pat = np.mean([s["p1_m"] for s in pt], 0)
    tib = np.mean([s["p2_m"] for s in pt], 0)
    lig = dict(patella=pat, tibia=tib, slack=float(np.mean([s["slack_length_m"] for s in pt])),
               length0=float(np.linalg.norm(pat + PATELLA_OFFSET_M - tib)), n=len(pt))
    stabs = {}
    for name in ("mPFL", "lPFL"):
        ss = [s for s in st if s["name"].startswith(name)]
        assert all(s["p1_body"] == "femur_distal_r" and s["p2_body"] == "patella_r" for s in ss)
        k = np.array([s["k_N"] for s in ss])
        fem = np.mean([s["p1_m"] for s in ss], 0)
        pat_ = np.mean([s["p2_m"] for s in ss], 0)
        # strand strains at the zero pose, recomputed from the points (patella at the pf_r default)
        eps = np.array([np.linalg.norm(np.array(s["p2_m"]) + PATELLA_OFFSET_M - np.array(s["p1_m"]))
                        / s["slack_length_m"] - 1.0 for s in ss])
        stabs[name] = dict(femur=fem, patella=pat_, k=float(k.sum()), eps=float((k * eps).sum() / k.sum()),
                           length=float(np.linalg.norm(pat_ + PATELLA_OFFSET_M - fem)), n=len(ss),
                           eps_file=float((k * np.array([s["reference_strain"] for s in ss])).sum() / k.sum()))
    return lig, stabs


def fmt(v):
    if np.ndim(v) == 0:
        return repr(float(v))
    return "[" + ", ".join(repr(float(e)) for e in v) + "]"


def write_toml(path, axis, grooves, facets, lig, stabs):
    L = []
    a = L.append
    a("# knee3d patellofemoral geometry (SI: m, rad). WRITTEN BY docs/scripts/fit_patellofemoral.py; do not edit by hand.")
    a("# Source: Lenhart et al. 2015 knee (Ann Biomed Eng 43:2675), OpenSim JAM meshes and model")
    a("# (opensim-jam-org/jam-resources, clnsmith/opensim-jam; Apache-2.0): lenhart2015-R-femur-subchondral-bone.stl,")
    a("# lenhart2015-R-patella-cartilage.stl, lenhart2015.osim strands PT*, mPFL*, lPFL* (via knee-parameters.json).")
    a("# Frames: F = femur_distal_r, P = patella_r, T = tibia_proximal_r (x anterior, y proximal, z lateral; right knee).")
    a("")
    a("[groove]")
    a(f"femoral_cartilage_thickness_m = {CARTILAGE_M!r}  # Lenhart 2015 nominal 3 mm; bone faces offset by it before the fit")
    a(f"axis_point_m = {fmt(axis)}  # (x_c, y_c) of the polar axis (parallel to z_F); grid search minimizing the fit rms")
    for side in ("medial", "lateral"):
        g = grooves[side]
        a("")
        a(f"[groove.{side}]  # rho = sum c_ij s^i w^j, s = (theta - theta_center)/theta_scale, w = (z - z_center)/z_scale;")
        a("# theta = atan2(-(y - y_c), x - x_c) (0 anterior, + distal); fitted to the offset femur subchondral bone, faces with")
        a(f"# outward normal within {np.degrees(np.arccos(MIN_RADIAL_NORMAL)):.0f} deg of radial, angle about z_F {REGION_DEG} deg, "
          f"{'z < ' if side == 'medial' else 'z >= '}{Z_SPLIT_M * 1e3:.0f} mm, z in {tuple(float(1e3 * v) for v in Z_LIMITS_M)} mm; "
          f"{g['n']} faces, area weighted least squares")
        a(f"theta_center_rad = {g['theta_center']!r}")
        a(f"theta_scale_rad = {float(THETA_SCALE_RAD)!r}")
        a(f"z_center_m = {g['z_center']!r}")
        a(f"z_scale_m = {Z_SCALE_M!r}")
        a("# order of the 15 terms (i, j): " + " ".join(f"({i},{j})" for i, j in EXPONENTS))
        a(f"coefficients_m = {fmt(g['coefficients'])}")
        a(f"theta_range_rad = {fmt(g['theta_range'])}  # fitted data: {np.degrees(g['theta_range'][0]):.1f} .. "
          f"{np.degrees(g['theta_range'][1]):.1f} deg")
        a(f"z_range_m = {fmt(g['z_range'])}  # fitted data")
        a(f"support_theta_rad = {fmt(g['support'][0])}  # centres of {SUPPORT_BINS} theta bins of the data")
        a(f"support_z_min_m = {fmt(g['support'][1])}  # z extent of the data per bin")
        a(f"support_z_max_m = {fmt(g['support'][2])}")
        a(f"rms_m = {g['rms']!r}  # fit report (radial residual); 95th percentile {g['p95'] * 1e3:.2f} mm")
        a(f"max_abs_error_m = {g['max_abs']!r}  # fit report")
    a("")
    a("[facets]")
    a(f"interfacet_angle_deg = {float(facets['angle'])!r}  # Kim 1998: 130 deg; fitted planes make {facets['old_angle']:.2f} deg")
    for side in ("medial", "lateral"):
        a("")
        a(f"[facets.{side}]  # knee-parameters.md 4.4 plane fit to the patella cartilage, rotated "
          f"{(INTERFACET_DEG - facets['old_angle']) / 2:.2f} deg about the ridge line (opened symmetrically to 130 deg)")
        a(f"point_m = {fmt(facets['points'][side])}  # area centroid of the facet's cartilage faces, projected on the plane")
        a(f"normal = {fmt(facets['normals'][side])}  # outward unit normal in P, from the patella toward the femur")
    a("")
    a(f"[patellar_ligament]  # Lenhart 2015 PT1..PT{lig['n']} strands (k = 3000 N/strain each)")
    a(f"patella_point_m = {fmt(lig['patella'])}  # patellar apex: mean of the strand attachments, P")
    a(f"tibia_point_m = {fmt(lig['tibia'])}  # tibial tuberosity: mean of the strand attachments, T")
    a(f"slack_length_mean_m = {lig['slack']!r}  # mean strand slack length")
    a(f"length_zero_pose_m = {lig['length0']!r}  # |patella point + pf_r default (0.053, 0.005, 0.004) m - tibia point| at q = 0")
    a("")
    a("[stabilizers]  # soft patellar stabilizers, femur -> patella; Blankevoort 1991 law (knee3d ligament law)")
    for name, s in stabs.items():
        a("")
        a(f"[stabilizers.{name}]  # Lenhart 2015 {name}1..{s['n']} lumped: k = sum, points = means, "
          "reference strain = k-weighted mean strand strain at q = 0")
        a(f"femur_point_m = {fmt(s['femur'])}  # F")
        a(f"patella_point_m = {fmt(s['patella'])}  # P")
        a(f"stiffness = {s['k']!r}  # N per unit strain")
        a(f"reference_strain = {s['eps']!r}  # recomputed from the strand points and slack lengths (file values give "
          f"{s['eps_file']:.4f})")
        a(f"reference_length_m = {s['length']!r}  # between the mean points, patella at the pf_r default, q = 0")
    Path(path).write_text("\n".join(L) + "\n")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, default=DEFAULT_DATA)
    ap.add_argument("--out", type=Path, default=DEFAULT_OUT)
    args = ap.parse_args(argv)
    pts, nrm, area = articular_samples(args.data / "meshes" / "lenhart2015-R-femur-subchondral-bone.stl", CARTILAGE_M)
    axis, grooves = choose_axis(pts, nrm, area)
    facets = open_facets(args.data)
    lig, stabs = ligament_and_stabilizers(args.data)
    write_toml(args.out, axis, grooves, facets, lig, stabs)
    print(f"axis (x_c, y_c) = {np.round(axis * 1e3, 1)} mm")
    for side, g in grooves.items():
        print(f"{side}: rms {g['rms'] * 1e3:.2f} mm, p95 {g['p95'] * 1e3:.2f} mm, max {g['max_abs'] * 1e3:.2f} mm, "
              f"theta {np.degrees(g['theta_range'][0]):.1f}..{np.degrees(g['theta_range'][1]):.1f} deg, "
              f"z {g['z_range'][0] * 1e3:.1f}..{g['z_range'][1] * 1e3:.1f} mm, {g['n']} faces")
    print(f"facets: {facets['old_angle']:.2f} -> {facets['angle']:.2f} deg; areas (mm^2) "
          f"{ {k: round(v * 1e6) for k, v in facets['areas'].items()} }")
    print(f"PT: slack mean {lig['slack'] * 1e3:.2f} mm, zero-pose length {lig['length0'] * 1e3:.2f} mm")
    for k, s in stabs.items():
        print(f"{k}: k {s['k']:.0f} N, eps_ref {s['eps']:.4f} (file {s['eps_file']:.4f}), L_ref {s['length'] * 1e3:.2f} mm")
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
