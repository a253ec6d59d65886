"""Build the hand's data files from the published tables.

``python -m twin.hand.build [--shared DIR]`` regenerates, under ``urdf/``, from the reference data folder
``DIR`` (default ``$TWIN_SHARED``; it holds ``real/uskin_geometry``):

* ``allegro_right.urdf``          — uSkin hand, finger base raised 4 mm (xela.xacro HEAD / r2c; shipped default)
* ``allegro_right_lift2p5mm.urdf`` — uSkin hand as in ahrcpcpn.urdf (2.5 mm lift, thumb tweaks)
* ``meshes/*.obj``                 — curved-fingertip collision hulls (trimesh)
* ``uskin_layout.csv``             — 368 taxels, server order, xela_models (2021) palm numbering (default)
* ``uskin_layout_r2c.csv``         — the same with the r2c (2026) palm numbering
* ``uskin_tokens.toml``            — the 19 ViT tokens (4x4 taxel grids) and the dead-module mask
* ``allegro_left.urdf``, ``uskin_layout_left.csv`` — a LEFT hand: the right one mirrored (y -> -y)

Kinematics are the Allegro v4 joint table (the Allegro SDK's URDF, simlabrobotics/allegro_hand_ros_v4),
limits the full xacro limits minus the 0.1 rad safety margin (== the URDF limits), masses
those of the uSkin-equipped hand (XELA's xela_models xela.xacro); inertias are computed from the collision
geometry (the reference's off-diagonal terms are not physical).
"""
from __future__ import annotations

import argparse
import csv
import math
import os
from dataclasses import dataclass
from pathlib import Path
from xml.sax.saxutils import quoteattr

import numpy as np

# ------------------------------- kinematics (allegro_hand_ros_v4 allegro_hand_description_right.urdf)
FINGER_BASES = {  # finger: (base joint index, origin xyz, origin rpy)
    "index": (0, (0.0, 0.0435, -0.001542), (-0.08726646255, 0.0, 0.0)),
    "middle": (4, (0.0, 0.0, 0.0007), (0.0, 0.0, 0.0)),
    "ring": (8, (0.0, -0.0435, -0.001542), (0.08726646255, 0.0, 0.0)),
}
FULL_LIMITS = {  # full (xacro) limits per finger joint position 0..3 and thumb 12..15
    0: (-0.57, 0.57), 1: (-0.296, 1.71), 2: (-0.274, 1.809), 3: (-0.327, 1.718),
    12: (0.363, 1.496), 13: (-0.205, 1.263), 14: (-0.289, 1.744), 15: (-0.262, 1.819),
}
SAFETY_MARGIN_RAD = 0.1
# Real torque limits (N·m): the Allegro SDK's per-joint PWM max (AllegroHandDrv.cpp) / 1200
TORQUE_LIMITS_NM = {0: 0.3125, 1: 0.5625, 2: 0.375, 3: 0.2375, 12: 0.4375, 13: 0.3375, 14: 0.225, 15: 0.225}
# Stock damping/friction of the Allegro SDK's URDF
DAMPING_FRICTION = {0: (3, 10), 1: (3, 5), 2: (8, 10), 3: (10, 12), 12: (3, 10), 13: (3, 5), 14: (3, 10), 15: (3, 12)}

LINK_W_X = 0.0196  # finger link width (palmar axis), m
LINK_D_Y = 0.0275  # finger link depth (lateral axis), m
FINGER_LEN = {1: 0.054, 2: 0.0384, 3: 0.0387}

# Masses with sensors mounted (uSkin-equipped hand: XELA's xela_models xela.xacro), kg.
MASS_KG = {
    "palm_link": 0.4288,
    "finger": {0: 0.0127, 1: 0.0809, 2: 0.0447, 3: 0.0404},
    "thumb": {12: 0.0176, 13: 0.0127, 14: 0.0457, 15: 0.0753},
}
TIP_FRAME_MASS_KG = 0.001  # the fixed *_tip frame link; taken out of the distal link's mass


@dataclass(frozen=True)
class Variant:
    name: str
    finger_lift_m: float  # added to joint_1/5/9 origin z (stock 0.0164)
    thumb_base_z_m: float
    thumb_j14: tuple[float, float]  # (z_m, pitch_rad)
    note: str
    mirror: bool = False  # left hand: the right hand mirrored through the palm's x-z plane (y -> -y)


VARIANTS = {
    "uskin_4mm": Variant("uskin_4mm", 0.004, -0.045987, (0.0177, 0.0),
                         "xela.xacro HEAD and the 2026 r2c description: finger base raised 4 mm "
                         "('Move finger up by 4 mm', xela_models README 2021-09-13); stock thumb"),
    "uskin_2p5mm": Variant("uskin_2p5mm", 0.0025, -0.046487, (0.0197, math.radians(-1.0)),
                           "ahrcpcpn.urdf (xela.xacro @832ad3c): 2.5 mm lift, thumb base -0.5 mm, "
                           "joint_14 +2 mm and -1 deg pitch"),
    "stock": Variant("stock", 0.0, -0.045987, (0.0177, 0.0), "stock Allegro v4 (no uSkin)"),
    "uskin_4mm_left": Variant("uskin_4mm_left", 0.004, -0.045987, (0.0177, 0.0),
                              "LEFT hand: the uskin_4mm right hand mirrored through the palm x-z plane (y -> -y); "
                              "joint axes mirrored so positive flexion still closes the hand", mirror=True),
}
DEFAULT_VARIANT = "uskin_4mm"
URDF_FILES = {"uskin_4mm": "allegro_right.urdf", "uskin_2p5mm": "allegro_right_lift2p5mm.urdf",
              "uskin_4mm_left": "allegro_left.urdf"}

HOME_POSE_DEG = [0, -10, 45, 45, 0, -10, 45, 45, 5, -5, 50, 45, 60, 25, 15, 45]


def joint_table(variant: Variant) -> list[dict]:
    """Rows: name, parent, child, xyz, rpy, axis, lower, upper, for the 16 revolute + 4 tip joints."""
    rows: list[dict] = []
    for finger, (j0, xyz, rpy) in FINGER_BASES.items():
        parent = "palm_link"
        for k in range(4):
            j = j0 + k
            if k == 0:
                o_xyz, o_rpy, axis = xyz, rpy, (0, 0, 1)
            else:
                z = {1: 0.0164 + variant.finger_lift_m, 2: 0.054, 3: 0.0384}[k]
                o_xyz, o_rpy, axis = (0.0, 0.0, z), (0.0, 0.0, 0.0), (0, 1, 0)
            lo, hi = FULL_LIMITS[k]
            rows.append(dict(name=f"joint_{j}.0", parent=parent, child=f"link_{j}.0", xyz=o_xyz, rpy=o_rpy,
                             axis=axis, lower=lo + SAFETY_MARGIN_RAD, upper=hi - SAFETY_MARGIN_RAD, index=j,
                             finger=finger, position=k))
            parent = f"link_{j}.0"
        rows.append(dict(name=f"joint_{j0 + 3}.0_tip", parent=parent, child=f"link_{j0 + 3}.0_tip",
                         xyz=(0.0, 0.0, 0.0267), rpy=(0.0, 0.0, 0.0), axis=None))
    thumb = [
        (12, "palm_link", (-0.0182, 0.019333, variant.thumb_base_z_m), (0.0, -1.65806278845, -1.5707963259), (-1, 0, 0)),
        (13, "link_12.0", (-0.027, 0.005, 0.0399), (0.0, 0.0, 0.0), (0, 0, 1)),
        (14, "link_13.0", (0.0, 0.0, variant.thumb_j14[0]), (0.0, variant.thumb_j14[1], 0.0), (0, 1, 0)),
        (15, "link_14.0", (0.0, 0.0, 0.0514), (0.0, 0.0, 0.0), (0, 1, 0)),
    ]
    for j, parent, xyz, rpy, axis in thumb:
        lo, hi = FULL_LIMITS[j]
        rows.append(dict(name=f"joint_{j}.0", parent=parent, child=f"link_{j}.0", xyz=xyz, rpy=rpy, axis=axis,
                         lower=lo + SAFETY_MARGIN_RAD, upper=hi - SAFETY_MARGIN_RAD, index=j, finger="thumb",
                         position=j - 12))
    rows.append(dict(name="joint_15.0_tip", parent="link_15.0", child="link_15.0_tip", xyz=(0.0, 0.0, 0.0423),
                     rpy=(0.0, 0.0, 0.0), axis=None))
    if variant.mirror:
        for r in rows:
            x, y, z = r["xyz"]
            ro, pi, ya = r["rpy"]
            r["xyz"], r["rpy"] = (x, -y, z), (-ro, pi, -ya)  # M R M with M = diag(1, -1, 1)
            if r["axis"] is not None:  # M R(a, q) M = R(-M a, q): the same angle closes the hand
                ax, ay, az = r["axis"]
                r["axis"] = (-ax, ay, -az)
    return rows


def mirror_geometry(geo: dict[str, list]) -> dict[str, list]:
    """Collision shapes of the left hand: boxes and hull points mirrored y -> -y."""
    out: dict[str, list] = {}
    for link, shapes in geo.items():
        out[link] = []
        for sh in shapes:
            if isinstance(sh, Box):
                cx, cy, cz = sh.center
                out[link].append(Box(sh.size, (cx, -cy, cz), sh.name))
            else:
                v = sh.vertices.copy()
                v[:, 1] *= -1
                out[link].append(Mesh(sh.filename.replace(".obj", "_left.obj"), v, sh.name))
    return out


def mirror_layout(rows: list[dict]) -> list[dict]:
    """The taxel layout of the left hand (same server order): positions and frames mirrored y -> -y;
    shear_y = normal x shear_x keeps every taxel frame right-handed."""
    out = []
    for r in rows:
        m = dict(r)
        m["y_m"], m["normal_y"], m["shear_x_y"] = -r["y_m"], -r["normal_y"], -r["shear_x_y"]
        n = np.array([m["normal_x"], m["normal_y"], m["normal_z"]])
        x = np.array([m["shear_x_x"], m["shear_x_y"], m["shear_x_z"]])
        y = np.cross(n, x)
        m["shear_y_x"], m["shear_y_y"], m["shear_y_z"] = y
        m["joint_name"] = r["joint_name"].replace("x_taxel_1_", "x_taxel_0_", 1)
        out.append(m)
    return out


# ---------------------------------------------------------------- geometry helpers
def rpy_matrix(rpy) -> np.ndarray:
    """URDF fixed-axis roll-pitch-yaw: R = Rz(yaw) Ry(pitch) Rx(roll)."""
    r, p, y = rpy
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def read_csv(path: Path) -> list[dict]:
    with open(path, newline="") as fh:
        return list(csv.DictReader(fh))


@dataclass
class Box:
    size: tuple[float, float, float]
    center: tuple[float, float, float]
    name: str


@dataclass
class Mesh:
    filename: str  # relative to urdf/
    vertices: np.ndarray
    name: str


def _module_cover(taxels_link: np.ndarray, normal_axis: int, surface: float, thickness: float, pad: float,
                  name: str) -> Box:
    """A box whose outer face (+normal_axis) is at ``surface`` and which spans the taxels plus ``pad``."""
    lo = taxels_link.min(axis=0) - pad
    hi = taxels_link.max(axis=0) + pad
    lo[normal_axis] = surface - thickness
    hi[normal_axis] = surface
    return Box(tuple((hi - lo).tolist()), tuple(((hi + lo) / 2).tolist()), name)


def collision_geometry(layout: list[dict]) -> dict[str, list]:
    """Collision shapes per link, in link coordinates, shaped so every taxel lies on them."""
    by_module: dict[str, list[dict]] = {}
    for row in layout:
        by_module.setdefault(row["module_id"], []).append(row)

    def pts(mid: str) -> np.ndarray:
        return np.array([[float(r["x_m"]), float(r["y_m"]), float(r["z_m"])] for r in by_module[mid]])

    geo: dict[str, list] = {"palm_link": [Box((0.0408, 0.1130, 0.095), (-0.0093, 0.0, -0.0475), "palm")]}
    # Palm pad carrying modules 51-53: one slab from the palm face (x = 0.0111) to the taxel plane.
    palm_pts = np.vstack([pts(m) for m in ("51", "52", "53")])
    surface = float(palm_pts[:, 0].max())
    lo = np.array([0.0111, -0.0540, palm_pts[:, 2].min() - 0.0045])
    hi = np.array([surface, 0.0540, palm_pts[:, 2].max() + 0.0045])
    geo["palm_link"].append(Box(tuple((hi - lo).tolist()), tuple(((hi + lo) / 2).tolist()), "palm_pad"))

    hw, hd = LINK_W_X / 2, LINK_D_Y / 2
    for finger, (j0, _, _) in FINGER_BASES.items():
        d = {0: "0", 4: "2", 8: "3"}[j0]  # XELA finger digit (1=index,2=middle,3=ring)
        d = {0: "1", 4: "2", 8: "3"}[j0]
        l0, l1, l2, l3 = (f"link_{j0 + k}.0" for k in range(4))
        geo[l0] = [Box((LINK_W_X, LINK_D_Y, 0.016), (0.0, 0.0, 0.0085), "knuckle")]
        geo[l1] = [Box((LINK_W_X, LINK_D_Y, FINGER_LEN[1] - 0.002), (0.0, 0.0, FINGER_LEN[1] / 2), "proximal")]
        for seg in ("0", "1"):
            p = pts(d + seg)
            geo[l1].append(_module_cover(p, 0, float(p[:, 0].max()), float(p[:, 0].max()) - hw + 0.0005, 0.0022,
                                         f"cover_{d}{seg}"))
        geo[l2] = [Box((LINK_W_X, LINK_D_Y, FINGER_LEN[2] - 0.002), (0.0, 0.0, FINGER_LEN[2] / 2), "medial")]
        p = pts(d + "2")
        geo[l2].append(_module_cover(p, 0, float(p[:, 0].max()), float(p[:, 0].max()) - hw + 0.0005, 0.0022,
                                     f"cover_{d}2"))
        geo[l3] = [Mesh("meshes/curved_tip_finger.obj", _tip_hull_points(pts(d + "3"), 0.001), "curved_tip")]
    # Thumb
    geo["link_12.0"] = [Box((0.030, 0.030, 0.030), (-0.012, 0.003, 0.020), "thumb_base")]
    geo["link_13.0"] = [Box((LINK_W_X, LINK_D_Y, 0.0157), (0.0, 0.0, 0.0088), "thumb_knuckle")]
    geo["link_14.0"] = [Box((LINK_W_X, LINK_D_Y, 0.0494), (0.0, 0.0, 0.0257), "thumb_proximal")]
    p = pts("01")
    geo["link_14.0"].append(_module_cover(p, 0, float(p[:, 0].max()), float(p[:, 0].max()) - hw + 0.0005, 0.0022,
                                          "cover_01"))
    p = pts("02")
    geo["link_15.0"] = [_module_cover(p, 0, float(p[:, 0].max()), float(p[:, 0].max()) + hw, 0.0022, "cover_02")]
    geo["link_15.0"].append(Mesh("meshes/curved_tip_thumb.obj", _tip_hull_points(pts("03"), 0.0005), "curved_tip"))
    return geo


def _tip_hull_points(taxels: np.ndarray, base_z: float) -> np.ndarray:
    """Points whose convex hull is the curved fingertip: the 30 taxels plus the back of the link."""
    hw, hd = LINK_W_X / 2, LINK_D_Y / 2
    z_top = taxels[:, 2].max()
    back = [(-hw, y, z_top - 0.012) for y in (-hd, hd)]
    back += [(-hw * 0.5, 0.0, z_top - 0.002), (-hw * 0.8, -hd * 0.6, z_top - 0.006), (-hw * 0.8, hd * 0.6, z_top - 0.006)]
    # a narrow base at the joint so the hull does not reach into the medial link when flexed
    back += [(x, y, base_z + 0.003) for x in (-0.5 * hw, 0.5 * hw) for y in (-0.8 * hd, 0.8 * hd)]
    return np.vstack([taxels, np.array(back)])


def _shape_mesh(shape):
    import trimesh  # imported on use: trimesh is heavy to load

    if isinstance(shape, Box):
        m = trimesh.creation.box(extents=shape.size)
        m.apply_translation(shape.center)
        return m
    return trimesh.convex.convex_hull(shape.vertices)


def link_mass_properties(shapes: list, mass_kg: float) -> tuple[np.ndarray, np.ndarray]:
    """COM (3,) m and inertia tensor (3,3) kg·m² about the COM, uniform density over the shapes."""
    import trimesh  # imported on use: trimesh is heavy to load

    mesh = trimesh.util.concatenate([_shape_mesh(s) for s in shapes])
    vol = sum(_shape_mesh(s).volume for s in shapes)
    mesh.density = mass_kg / vol
    return np.asarray(mesh.center_mass), np.asarray(mesh.moment_inertia)


# ---------------------------------------------------------------- layout
def build_layout(geometry_dir: Path, pose_file: str) -> list[dict]:
    """368 taxel rows in server order from ``uskin_geometry`` tables."""
    idx = {int(r["server_index"]): r for r in read_csv(geometry_dir / "server_index_map.csv")}
    poses = {int(r["server_index"]): r for r in read_csv(geometry_dir / pose_file)}
    in_module = {(r["xela_models_name"], int(r["taxel"])): r for r in read_csv(geometry_dir / "taxels_in_module.csv")}
    mounts = {r["module_id"]: r for r in read_csv(geometry_dir / "module_mounts.csv")}
    out = []
    for i in range(368):
        r, p = idx[i], poses[i]
        mid = r["module_id"]
        mtype = mounts[mid]["module_type"]
        n = np.array([float(p[f"normal_{a}"]) for a in "xyz"])
        x = np.array([float(p[f"local_x_axis_{a}"]) for a in "xyz"])
        y = np.cross(n, x)
        tm = in_module.get((mounts[mid]["xela_models_name"], int(r["taxel"])), {})
        out.append(dict(
            server_index=i, module_id=mid, module_type=mtype, finger=r["finger"], link=p["allegro_link"],
            taxel=int(r["taxel"]), row=int(tm["grid_row"]) - 1 if tm.get("grid_row") else -1,
            col=int(tm["grid_col"]) - 1 if tm.get("grid_col") else -1,
            x_m=float(p["x_m"]), y_m=float(p["y_m"]), z_m=float(p["z_m"]),
            normal_x=n[0], normal_y=n[1], normal_z=n[2], shear_x_x=x[0], shear_x_y=x[1], shear_x_z=x[2],
            shear_y_x=y[0], shear_y_y=y[1], shear_y_z=y[2], joint_name=r["joint_name_right_hand"],
        ))
    return out


LAYOUT_FIELDS = ["server_index", "module_id", "module_type", "finger", "link", "taxel", "row", "col", "x_m", "y_m",
                 "z_m", "normal_x", "normal_y", "normal_z", "shear_x_x", "shear_x_y", "shear_x_z", "shear_y_x",
                 "shear_y_y", "shear_y_z", "joint_name"]


def write_layout(rows: list[dict], path: Path, header: str) -> None:
    with open(path, "w", newline="") as fh:
        fh.write(header)
        w = csv.DictWriter(fh, fieldnames=LAYOUT_FIELDS, lineterminator="\n")
        w.writeheader()
        for r in rows:
            w.writerow({k: (f"{v:.7g}" if isinstance(v, float) else v) for k, v in r.items()})


# Fingertip 4x4 crop (uSCuAH taxel numbers): rows run proximal->distal reversed (row 0 distal),
# columns run across the pad: oblique +x side, pad +x, pad -x, oblique -x.
TIP_CROP = [[6, 12, 18, 22], [7, 13, 19, 23], [8, 14, 20, 24], [9, 15, 21, 25]]
TOKENS = (
    [("thumb_proximal", "01", None), ("thumb_distal", "02", None), ("thumb_tip", "03", "tip")]
    + [(f"{f}_{s}", f"{d}{k}", None) for f, d in (("index", "1"), ("middle", "2"), ("ring", "3"))
       for s, k in (("proximal_b", "0"), ("proximal_a", "1"), ("medial", "2"))]
    + [(f"{f}_tip", f"{d}3", "tip") for f, d in (("index", "1"), ("middle", "2"), ("ring", "3"))]
    + [("palm_51", "51", "cols0_3"), ("palm_52", "52", "cols0_3"), ("palm_53_a", "53", "cols0_3"),
       ("palm_53_b", "53", "cols2_5")]
)


def build_tokens(layout: list[dict]) -> list[dict]:
    """19 tokens, each a 4x4 grid of server indices (row-major)."""
    lookup = {(r["module_id"], r["taxel"]): r["server_index"] for r in layout}
    tokens = []
    for name, mid, crop in TOKENS:
        if crop is None:  # 4x4 module, taxel number = row*4 + col + 1
            grid = [[lookup[(mid, r * 4 + c + 1)] for c in range(4)] for r in range(4)]
        elif crop == "tip":
            grid = [[lookup[(mid, TIP_CROP[r][c])] for c in range(4)] for r in range(4)]
        else:  # 4x6 palm module, taxel = row*6 + col + 1
            c0 = 0 if crop == "cols0_3" else 2
            grid = [[lookup[(mid, r * 6 + c0 + c + 1)] for c in range(4)] for r in range(4)]
        tokens.append(dict(name=name, module_id=mid, crop=crop or "full", grid=grid))
    return tokens


def write_tokens(tokens: list[dict], path: Path) -> None:
    lines = [
        "# ViT token map: 19 tokens x (4x4 taxels x 3 axes) = 912 values (paper, Sec. III-A/C).",
        "# grid = server indices, row-major; a token's 48 values are grid taxels in order, x,y,z each.",
        "# Fingertips: a 4x4 crop of the 30-taxel uSCuAH (the palmar pad + its two oblique rows).",
        "# Palm: modules 51 and 52 give columns 0-3; module 53 feeds two overlapping tokens",
        "# (columns 0-3 and 2-5) so all its 24 taxels reach the ViT.",
        "# dead_modules: module ids whose tokens are masked (zeroed) - the paper ran with one broken patch.",
        "schema_version = 1",
        "dead_modules = []",
        "",
    ]
    for t in tokens:
        lines += ["[[token]]", f"name = {quoteattr(t['name'])}".replace("'", '"'), f'module_id = "{t["module_id"]}"',
                  f'crop = "{t["crop"]}"', "grid = [" + ", ".join(str(r) for r in t["grid"]) + "]", ""]
    path.write_text("\n".join(lines))


# ---------------------------------------------------------------- URDF writer
def _fmt(v) -> str:
    return " ".join(f"{float(x):.10g}" for x in v)


def write_urdf(variant: Variant, geo: dict[str, list], path: Path) -> None:
    rows = joint_table(variant)
    links = ["palm_link"] + [r["child"] for r in rows]
    side = "left" if variant.mirror else "right"
    model = "XR23AHLCPP" if variant.mirror else "XR23AHRCPP"
    out = ['<?xml version="1.0"?>',
           f'<!-- Allegro Hand v4 ({side}) with XELA uSkin {model}, variant "{variant.name}": {variant.note}.',
           "     Generated by `python -m twin.hand.build`; do not edit by hand.",
           "     Joint table: simlabrobotics/allegro_hand_ros_v4 (limits = full xacro limits - 0.1 rad).",
           "     Masses: uSkin-equipped hand (xela.xacro); inertias computed from this collision geometry.",
           "     effort = real torque limit (N m, PWM max / 1200); velocity 7 rad/s as in the reference. -->",
           f'<robot name="allegro_{side}_uskin" twin_variant="{variant.name}">']
    masses = {}
    for j0 in (0, 4, 8):
        for k in range(4):
            masses[f"link_{j0 + k}.0"] = MASS_KG["finger"][k] - (TIP_FRAME_MASS_KG if k == 3 else 0.0)
        masses[f"link_{j0 + 3}.0_tip"] = TIP_FRAME_MASS_KG
    for j in range(12, 16):
        masses[f"link_{j}.0"] = MASS_KG["thumb"][j] - (TIP_FRAME_MASS_KG if j == 15 else 0.0)
    masses["link_15.0_tip"] = TIP_FRAME_MASS_KG
    masses["palm_link"] = MASS_KG["palm_link"]
    for link in links:
        shapes = geo.get(link, [])
        out.append(f'  <link name="{link}">')
        if shapes:
            com, inertia = link_mass_properties(shapes, masses[link])
        else:
            com = np.zeros(3)
            i = 2.0 / 5.0 * masses[link] * 0.004 ** 2
            inertia = np.eye(3) * i
        out.append("    <inertial>")
        out.append(f'      <origin xyz="{_fmt(com)}" rpy="0 0 0"/>')
        out.append(f'      <mass value="{masses[link]:.6g}"/>')
        out.append('      <inertia ixx="%.6e" ixy="%.6e" ixz="%.6e" iyy="%.6e" iyz="%.6e" izz="%.6e"/>' % (
            inertia[0, 0], inertia[0, 1], inertia[0, 2], inertia[1, 1], inertia[1, 2], inertia[2, 2]))
        out.append("    </inertial>")
        for s in shapes:
            if isinstance(s, Box):
                g = f'<box size="{_fmt(s.size)}"/>'
                origin = f'<origin xyz="{_fmt(s.center)}" rpy="0 0 0"/>'
            else:
                g = f'<mesh filename="{s.filename}" scale="1 1 1"/>'
                origin = '<origin xyz="0 0 0" rpy="0 0 0"/>'
            colour = "0.15 0.15 0.15 1" if not s.name.startswith(("cover", "palm_pad", "curved")) else "0.85 0.85 0.8 1"
            out.append(f'    <visual name="{s.name}">{origin}<geometry>{g}</geometry>'
                       f'<material name="{"skin" if colour.startswith("0.85") else "body"}"><color rgba="{colour}"/></material></visual>')
            out.append(f'    <collision name="{s.name}">{origin}<geometry>{g}</geometry></collision>')
        out.append("  </link>")
    for r in rows:
        if r["axis"] is None:
            out.append(f'  <joint name="{r["name"]}" type="fixed"><parent link="{r["parent"]}"/><child link="{r["child"]}"/>'
                       f'<origin xyz="{_fmt(r["xyz"])}" rpy="{_fmt(r["rpy"])}"/></joint>')
            continue
        key = r["position"] if r["finger"] != "thumb" else r["index"]
        damping, friction = DAMPING_FRICTION[key]
        out.append(f'  <joint name="{r["name"]}" type="revolute"><parent link="{r["parent"]}"/><child link="{r["child"]}"/>'
                   f'<origin xyz="{_fmt(r["xyz"])}" rpy="{_fmt(r["rpy"])}"/><axis xyz="{_fmt(r["axis"])}"/>'
                   f'<limit lower="{r["lower"]:.6g}" upper="{r["upper"]:.6g}" effort="{TORQUE_LIMITS_NM[key]}" velocity="7"/>'
                   f'<dynamics damping="{damping * 0.01:.4g}" friction="{friction * 0.001:.4g}"/></joint>')
    out.append("</robot>\n")
    path.write_text("\n".join(out))


def write_mesh(shape: Mesh, urdf_dir: Path) -> None:
    import trimesh  # imported on use: trimesh is heavy to load

    hull = trimesh.convex.convex_hull(shape.vertices)
    (urdf_dir / shape.filename).parent.mkdir(parents=True, exist_ok=True)
    text = "# curved uSkin fingertip hull (link frame, m), generated by twin.hand.build\n"
    text += "".join(f"v {v[0]:.7f} {v[1]:.7f} {v[2]:.7f}\n" for v in hull.vertices)
    text += "".join(f"f {a + 1} {b + 1} {c + 1}\n" for a, b, c in hull.faces)
    (urdf_dir / shape.filename).write_text(text)


def build(shared: Path, urdf_dir: Path) -> None:
    gdir = shared / "real" / "uskin_geometry"
    layout = build_layout(gdir, "taxel_pose_in_link.csv")
    layout_r2c = build_layout(gdir, "taxel_pose_in_link_r2c.csv")
    urdf_dir.mkdir(parents=True, exist_ok=True)
    hdr = ("# XR23AHRCPP taxel layout, 368 rows in xela_server order. Positions (m) and frames in the Allegro link\n"
           "# frame: normal = outward surface normal (taxel +z), shear_x/shear_y = the sensor's shear axes.\n"
           "# row/col: 0-based grid position inside flat modules (-1 for the curved tip).\n")
    write_layout(layout, urdf_dir / "uskin_layout.csv",
                 hdr + "# Palm numbering: xela_models 2021 (agrees with XELA's r-ah display grid). Default.\n")
    write_layout(layout_r2c, urdf_dir / "uskin_layout_r2c.csv",
                 hdr + "# Palm numbering: r2c 2026 (uSPa46_2409, rotated 180 deg about the normal). Selectable.\n")
    write_tokens(build_tokens(layout), urdf_dir / "uskin_tokens.toml")
    geo = collision_geometry(layout)
    for shapes in geo.values():
        for s in shapes:
            if isinstance(s, Mesh):
                write_mesh(s, urdf_dir)
    geo_left = mirror_geometry(geo)
    for shapes in geo_left.values():
        for sh in shapes:
            if isinstance(sh, Mesh):
                write_mesh(sh, urdf_dir)
    write_layout(mirror_layout(layout), urdf_dir / "uskin_layout_left.csv",
                 hdr.replace("XR23AHRCPP", "XR23AHLCPP (left)") + "# LEFT hand: the default right-hand layout mirrored "
                 "y -> -y (no public left-hand mounts; see README). Same server order.\n")
    for vname, fname in URDF_FILES.items():
        v = VARIANTS[vname]
        write_urdf(v, geo_left if v.mirror else geo, urdf_dir / fname)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    root = Path(__file__).resolve().parents[2]
    env = os.environ.get("TWIN_SHARED")
    ap.add_argument("--shared", type=Path, default=Path(env) if env else None, required=not env,
                    help="the reference data folder (holds real/uskin_geometry); default $TWIN_SHARED")
    ap.add_argument("--out", type=Path, default=root / "urdf")
    a = ap.parse_args(argv)
    build(a.shared, a.out)
    print(f"wrote {a.out}")


if __name__ == "__main__":
    main()
