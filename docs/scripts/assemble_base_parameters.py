"""Assemble knee3d/data/lenhart2015-base.toml (the uncalibrated knee) from the reference data.

Dev tool, run from the repository root with the project's reference data beside it:

    python docs/scripts/assemble_base_parameters.py ../shared/data

It reads ``knee-parameters.json`` (ligaments lumped from Lenhart et al. 2015 into Kim's 12
bundles, cartilage constants, femoral condyle ellipsoids, plateau centroids) and
``opensim/lenhart2015.osim`` (shank + foot masses). The package never reads these at run time.
Then ``knee3d calibrate-ligaments --params knee3d/data/lenhart2015-base.toml --out
knee3d/data/default.toml --force`` makes the shipped default.
"""

import json
import math
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np

from knee3d.parameters import (COMPARTMENTS, Condyle, ContactCompartment, KneeParameters, Ligament,
                               LigamentLaw, Plateau, Shank, save_parameters)

SUBJECT_MASS_KG = 68.0  # Kim's subjects (DESIGN section 1)
FEMORAL_CARTILAGE_M = 0.003  # Lenhart 2015 nominal cartilage thickness; matches the 3.0/2.75 mm bone-cartilage gap
KIM_SLOPES_DEG = {"medial": (2.0, 2.0), "lateral": (7.0, 2.0)}  # (posterior, toward periphery)


def shank_from_osim(osim: Path):
    """Shank+foot (tibia, talus, calcn, toes) mass and COM in tibia_proximal_r, ankle neutral."""
    root = ET.parse(osim).getroot()
    bodies = {b.get("name"): b for b in root.iter("Body")}
    total = sum(float(b.findtext("mass")) for b in bodies.values())

    def vec(text):
        return np.array([float(x) for x in text.split()])

    offsets = {}
    for j in root.iter():
        if j.tag.endswith("Joint") and j.get("name") in ("ankle_r", "subtalar_r", "mtp_r", "tibia_tibia_proximal_r"):
            for f in j.iter("PhysicalOffsetFrame"):
                offsets[j.get("name")] = vec(f.findtext("translation"))
    tibia_r = offsets["tibia_tibia_proximal_r"]  # tibia_r origin in tibia_proximal_r (no rotation)
    talus = tibia_r + offsets["ankle_r"]
    calcn = talus + offsets["subtalar_r"]
    toes = calcn + offsets["mtp_r"]
    parts = {"tibia_r": tibia_r, "talus_r": talus, "calcn_r": calcn, "toes_r": toes}
    m = sum(float(bodies[n].findtext("mass")) for n in parts)
    com = sum(float(bodies[n].findtext("mass")) * (o + vec(bodies[n].findtext("mass_center")))
              for n, o in parts.items()) / m
    return m * SUBJECT_MASS_KG / total, com, total


def main(data_dir: str) -> None:
    data = Path(data_dir)
    kp = json.loads((data / "knee-parameters.json").read_text())
    sources = {}
    ligs = []
    for b in kp["ligaments_lenhart2015_lumped_kim12"]["bundles"]:
        name = b["kim_bundle"]
        ligs.append(Ligament(name, float(b["k_N"]), float(b["reference_strain_kweighted"]),
                             tuple(b["femur_point_m"]), tuple(b["tibia_point_m"])))
        strands = ", ".join(b["lenhart_strands"])
        sources[f"ligaments.{name}"] = f"Lenhart 2015 strands {strands} lumped (knee-parameters.json ligaments_lenhart2015_lumped_kim12)"
        sources[f"ligaments.{name}.stiffness"] = "N/strain; sum of Lenhart 2015 strand linear_stiffness (lenhart2015.osim)"
        sources[f"ligaments.{name}.reference_strain"] = "k-weighted mean of Lenhart 2015 strand strains at the zero pose (uncalibrated)"
        sources[f"ligaments.{name}.femur_point_m"] = "mean of strand attachments, femur_distal_r (m)"
        sources[f"ligaments.{name}.tibia_point_m"] = "mean of strand attachments, tibia_proximal_r (m)"
    cart = kp["contact"]["proposal_for_kim_model"]
    contact = {c: ContactCompartment(cart["E_Pa"], cart["nu"], cart["h_total_m"]) for c in COMPARTMENTS}
    for c in COMPARTMENTS:
        sources[f"contact.{c}.youngs_modulus"] = "Pa; Lenhart 2015 Smith2018ContactMesh elastic_modulus (lenhart2015.osim)"
        sources[f"contact.{c}.poissons_ratio"] = "Lenhart 2015 Smith2018ContactMesh poissons_ratio"
        sources[f"contact.{c}.layer_thickness"] = "m, total femoral + tibial layer: 2 x Lenhart 2015 nominal 3 mm"
    condyles, plateaus = {}, {}
    geo = kp["geometry_lenhart2015"]
    cent = {"medial": (0.0019, -0.0226, -0.0161), "lateral": (-0.0007, -0.0215, 0.0200)}
    for c in COMPARTMENTS:
        e = geo["femoral_condyles"][c]["distal_posterior_m10_100deg"]
        condyles[c] = Condyle(tuple(e["ellipsoid_center_m"]), tuple(e["ellipsoid_semiaxes_xyz_m"]), FEMORAL_CARTILAGE_M)
        sources[f"condyles.{c}.center_m"] = "ellipsoid fit to the Lenhart 2015 femoral subchondral bone, normals -10..100 deg"
        sources[f"condyles.{c}.bone_semi_axes_m"] = "same fit, semi-axes along x, y, z of femur_distal_r (m)"
        sources[f"condyles.{c}.cartilage_thickness_m"] = "added to each semi-axis; Lenhart 2015 nominal 3 mm, = measured bone-to-tibial-cartilage gap"
        post, front = KIM_SLOPES_DEG[c]
        plateaus[c] = Plateau(cent[c], math.radians(post), math.radians(front))
        sources[f"plateaus.{c}.centroid_m"] = "compartment centroid on the Lenhart 2015 tibial cartilage"
        sources[f"plateaus.{c}.posterior_slope_deg"] = "Kim 1998 (brief; not verified against the paper)"
        sources[f"plateaus.{c}.frontal_slope_deg"] = f"Kim 1998 (brief): descends {'medially' if c == 'medial' else 'laterally'}"
    mass, com, total = shank_from_osim(data / "opensim" / "lenhart2015.osim")
    sources["shank.mass_kg"] = f"tibia+talus+calcn+toes of lenhart2015.osim, scaled by mass {SUBJECT_MASS_KG:g}/{total:.4g} kg"
    sources["shank.com_m"] = "combined centre of mass of the same bodies, ankle neutral, tibia_proximal_r (m)"
    sources["ligament_law.transition_strain"] = "2 eps_l with eps_l = 0.03 (Blankevoort 1991; OpenSim Blankevoort1991Ligament default)"
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import shank_inertia as si  # the inertia about the combined com (parallel axes), in T
    osim = si.Osim(data / "opensim" / "lenhart2015.osim")
    _, _, I = si.combine(si.parts_in_T(osim, si.SHANK_BODIES))
    inertia = tuple(round(float(v) * SUBJECT_MASS_KG / total, 8) for v in si.inertia_six(I))
    sources["shank.inertia_kg_m2"] = ("about the com, T axes (Ixx Iyy Izz Ixy Ixz Iyz, products as tensor entries); the "
                                      "same bodies, scaled as the mass (docs/scripts/shank_inertia.py)")
    params = KneeParameters(tuple(ligs), LigamentLaw(0.06), contact, condyles, plateaus,
                            Shank(round(mass, 4), tuple(round(float(x), 5) for x in com), inertia))
    header = ("knee3d parameters: UNCALIBRATED base knee assembled from Lenhart et al. 2015 (Ann Biomed Eng\n"
              "43:2675; OpenSim JAM jam-resources, Apache-2.0) by docs/scripts/assemble_base_parameters.py.\n"
              "SI units (m, N, Pa); angles in degrees where a key ends in _deg. Frames: femur_distal_r (F),\n"
              "tibia_proximal_r (T): x anterior, y proximal, z lateral (right knee); T = F at full extension.")
    out = Path(__file__).resolve().parents[2] / "knee3d" / "data" / "lenhart2015-base.toml"
    save_parameters(params, out, header, sources)
    print(f"wrote {out}")


if __name__ == "__main__":
    main(sys.argv[1] if len(sys.argv) > 1 else "../shared/data")
