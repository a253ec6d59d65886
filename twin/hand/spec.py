"""`HandSpec`: the Allegro + uSkin hand as data (joints, limits, gains, taxel layout, token map).

Everything else in `twin` gets the hand from :func:`load_hand`. Tactile arrays use the
xela_server order throughout: ``(..., 368, 3)`` = taxel × (x, y, z), the same order as the
``integer`` field of a xela_server frame.
"""
from __future__ import annotations

import csv
import math
import xml.etree.ElementTree as ET
from dataclasses import dataclass, field
from functools import lru_cache
from pathlib import Path

import numpy as np

from twin.assets import asset_dir
from twin.config import tomllib
from twin.core.constants import FINGERS, N_JOINTS, N_TAXELS, N_TOKENS, TOKEN_DIM

FINGER_JOINTS = {"index": (0, 1, 2, 3), "middle": (4, 5, 6, 7), "ring": (8, 9, 10, 11), "thumb": (12, 13, 14, 15)}
MODULE_TYPES = {"uSPa44": 16, "uSCuAH": 30, "uSPa46": 24}
# Host PD gains of the real hand (allegro_hand_parameters/gains_pd.yaml); tau = (kp*e - kd*qdot)/1200
KP = np.full(N_JOINTS, 4000.0)
KD = np.array([150, 200, 150, 150] * 3 + [300, 200, 200, 150], dtype=float)
PD_DIVISOR = 1200.0
HOME_POSE_DEG = (0, -10, 45, 45, 0, -10, 45, 45, 5, -5, 50, 45, 60, 25, 15, 45)
LAYOUTS = {"xela_models": "uskin_layout.csv", "r2c": "uskin_layout_r2c.csv", "left": "uskin_layout_left.csv"}
VARIANT_FILES = {"uskin_4mm": "allegro_right.urdf", "uskin_2p5mm": "allegro_right_lift2p5mm.urdf",
                 "uskin_4mm_left": "allegro_left.urdf"}


class HandSpecError(ValueError):
    """A malformed or inconsistent hand file; the message names the file and the entry."""


@dataclass(frozen=True)
class TaxelLayout:
    """The 368 taxels as vectorised arrays, indexed by xela_server index.

    pos_m (368, 3) m, normal / shear_x / shear_y (368, 3) unit vectors, all in the frame of
    ``link[i]``; row / col (368,) 0-based grid position in flat modules, -1 on curved tips.
    """

    source: Path
    module_id: np.ndarray  # (368,) str
    module_type: np.ndarray  # (368,) str
    finger: np.ndarray  # (368,) str
    link: np.ndarray  # (368,) str
    taxel: np.ndarray  # (368,) int, 1-based within module
    row: np.ndarray
    col: np.ndarray
    pos_m: np.ndarray
    normal: np.ndarray
    shear_x: np.ndarray
    shear_y: np.ndarray
    modules: tuple[str, ...]  # module ids in first-appearance order of the source table
    module_indices: dict[str, np.ndarray]  # module id -> server indices ordered by taxel number

    @property
    def frames(self) -> np.ndarray:
        """(368, 3, 3) rotation link<-taxel: columns shear_x, shear_y, normal."""
        return np.stack([self.shear_x, self.shear_y, self.normal], axis=-1)


@dataclass(frozen=True)
class TokenMap:
    """19 ViT tokens: ``index`` (19, 16) server indices, ``alive`` (19,) bool (dead-module mask)."""

    source: Path
    names: tuple[str, ...]
    module_ids: tuple[str, ...]
    index: np.ndarray
    alive: np.ndarray
    dead_modules: tuple[str, ...]


@dataclass(frozen=True)
class HandSpec:
    """The hand: 16 joints (index 0-3, middle 4-7, ring 8-11, thumb 12-15) and 368 taxels."""

    urdf_path: Path
    variant: str
    joint_names: tuple[str, ...]
    lower_rad: np.ndarray  # (16,)
    upper_rad: np.ndarray  # (16,)
    torque_limit_Nm: np.ndarray  # (16,)
    kp: np.ndarray  # (16,) host PD gain (PWM units per rad)
    kd: np.ndarray  # (16,) host PD gain (PWM units per rad/s)
    home_rad: np.ndarray  # (16,)
    links: tuple[str, ...]
    layout: TaxelLayout
    tokens: TokenMap
    finger_joints: dict[str, tuple[int, ...]] = field(default_factory=lambda: dict(FINGER_JOINTS))

    # ------------------------------------------------------------- joints
    def clip_joints(self, q_rad: np.ndarray) -> np.ndarray:
        """Clamp ``(..., 16)`` joint angles to the (safety-margined) limits."""
        return np.clip(q_rad, self.lower_rad, self.upper_rad)

    # ------------------------------------------------------------- tactile converters
    @staticmethod
    def flat_from_taxels(taxels: np.ndarray) -> np.ndarray:
        """``(..., 368, 3)`` -> ``(..., 1104)`` in xela_server ``integer`` order (x, y, z per taxel)."""
        taxels = np.asarray(taxels)
        if taxels.shape[-2:] != (N_TAXELS, 3):
            raise ValueError(f"expected (..., 368, 3), got {taxels.shape}")
        return taxels.reshape(*taxels.shape[:-2], N_TAXELS * 3)

    @staticmethod
    def taxels_from_flat(flat: np.ndarray) -> np.ndarray:
        """``(..., 1104)`` -> ``(..., 368, 3)``."""
        flat = np.asarray(flat)
        if flat.shape[-1] != N_TAXELS * 3:
            raise ValueError(f"expected (..., 1104), got {flat.shape}")
        return flat.reshape(*flat.shape[:-1], N_TAXELS, 3)

    def module_view(self, taxels: np.ndarray, module_id: str) -> np.ndarray:
        """One module of ``(..., 368, 3)``: (..., 4, 4, 3) uSPa44, (..., 4, 6, 3) uSPa46, (..., 30, 3) uSCuAH."""
        idx = self.layout.module_indices[module_id]
        sub = np.asarray(taxels)[..., idx, :]
        mtype = self.layout.module_type[idx[0]]
        if mtype == "uSPa44":
            return sub.reshape(*sub.shape[:-2], 4, 4, 3)
        if mtype == "uSPa46":
            return sub.reshape(*sub.shape[:-2], 4, 6, 3)
        return sub

    def token_view(self, taxels: np.ndarray, mask_dead: bool = True) -> np.ndarray:
        """``(..., 368, 3)`` -> ``(..., 19, 48)``; dead-module tokens are zeroed when ``mask_dead``."""
        taxels = np.asarray(taxels)
        tok = taxels[..., self.tokens.index, :]  # (..., 19, 16, 3)
        tok = tok.reshape(*tok.shape[:-3], N_TOKENS, TOKEN_DIM)
        if mask_dead and not self.tokens.alive.all():
            tok = tok * self.tokens.alive[:, None].astype(tok.dtype)
        return tok

    def token_flat(self, taxels: np.ndarray, mask_dead: bool = True) -> np.ndarray:
        """``(..., 368, 3)`` -> ``(..., 912)`` (the paper's tactile vector)."""
        tok = self.token_view(taxels, mask_dead)
        return tok.reshape(*tok.shape[:-2], N_TOKENS * TOKEN_DIM)

    @staticmethod
    def tokens_from_flat(flat: np.ndarray) -> np.ndarray:
        """``(..., 912)`` -> ``(..., 19, 48)``."""
        flat = np.asarray(flat)
        if flat.shape[-1] != N_TOKENS * TOKEN_DIM:
            raise ValueError(f"expected (..., 912), got {flat.shape}")
        return flat.reshape(*flat.shape[:-1], N_TOKENS, TOKEN_DIM)

    def taxels_from_tokens(self, tokens: np.ndarray, fill: np.ndarray | float = 0.0) -> np.ndarray:
        """Scatter ``(..., 19, 48)`` back to ``(..., 368, 3)``; taxels no token covers get ``fill``."""
        tokens = np.asarray(tokens)
        lead = tokens.shape[:-2]
        out = np.empty((*lead, N_TAXELS, 3), dtype=tokens.dtype)
        out[...] = fill
        out[..., self.tokens.index.reshape(-1), :] = tokens.reshape(*lead, N_TOKENS * 16, 3)
        return out

    def taxels_of_finger(self, finger: str) -> np.ndarray:
        """Server indices of one finger's taxels ('index', 'middle', 'ring', 'thumb', 'palm')."""
        return np.flatnonzero(self.layout.finger == finger)

    def summary(self) -> dict:
        """A JSON-able description (``twin info --json``)."""
        lay = self.layout
        per_link: dict[str, int] = {}
        for link in lay.link:
            per_link[str(link)] = per_link.get(str(link), 0) + 1
        return {
            "urdf": str(self.urdf_path),
            "variant": self.variant,
            "dof": N_JOINTS,
            "joints": [
                {"name": n, "lower_rad": float(lo), "upper_rad": float(hi), "torque_limit_Nm": float(t),
                 "home_rad": float(h)}
                for n, lo, hi, t, h in zip(self.joint_names, self.lower_rad, self.upper_rad, self.torque_limit_Nm,
                                           self.home_rad)
            ],
            "taxels": N_TAXELS,
            "tactile_values": N_TAXELS * 3,
            "layout": str(lay.source),
            "taxels_per_link": per_link,
            "modules": [
                {"module_id": m, "type": str(lay.module_type[lay.module_indices[m][0]]),
                 "link": str(lay.link[lay.module_indices[m][0]]), "taxels": int(len(lay.module_indices[m]))}
                for m in lay.modules
            ],
            "tokens": [{"name": n, "module_id": m, "alive": bool(a)}
                       for n, m, a in zip(self.tokens.names, self.tokens.module_ids, self.tokens.alive)],
            "token_values": N_TOKENS * TOKEN_DIM,
        }


# ----------------------------------------------------------------- loaders
def _parse_urdf(path: Path) -> tuple[dict[str, dict], set[str]]:
    try:
        root = ET.parse(path).getroot()
    except (ET.ParseError, OSError) as exc:
        raise HandSpecError(f"{path}: cannot parse URDF: {exc}") from exc
    if root.tag != "robot":
        raise HandSpecError(f"{path}: root element is <{root.tag}>, expected <robot>")
    links = set()
    for el in root.findall("link"):
        name = el.get("name")
        if not name:
            raise HandSpecError(f"{path}: a <link> has no name")
        if name in links:
            raise HandSpecError(f"{path}: duplicate link {name!r}")
        links.add(name)
    joints: dict[str, dict] = {}
    for el in root.findall("joint"):
        name = el.get("name", "")
        if name in joints:
            raise HandSpecError(f"{path}: duplicate joint {name!r}")
        parent, child = el.find("parent"), el.find("child")
        for tag, node in (("parent", parent), ("child", child)):
            if node is None or node.get("link") not in links:
                raise HandSpecError(f"{path}: joint {name!r}: {tag} link "
                                    f"{None if node is None else node.get('link')!r} is not a <link> of the URDF")
        info = {"type": el.get("type"), "parent": parent.get("link"), "child": child.get("link")}
        lim = el.find("limit")
        if el.get("type") == "revolute":
            if lim is None:
                raise HandSpecError(f"{path}: joint {name!r}: revolute joint without <limit>")
            try:
                info.update(lower=float(lim.get("lower")), upper=float(lim.get("upper")),
                            effort=float(lim.get("effort")))
            except (TypeError, ValueError) as exc:
                raise HandSpecError(f"{path}: joint {name!r}: bad <limit> ({exc})") from exc
            if not info["lower"] < info["upper"]:
                raise HandSpecError(f"{path}: joint {name!r}: lower limit >= upper limit")
        joints[name] = info
    return joints, links


def load_layout(path: Path, links: set[str] | None = None) -> TaxelLayout:
    """Read a ``uskin_layout*.csv``; raises HandSpecError naming the file and the row on bad data."""
    try:
        with open(path, newline="") as fh:
            rows = list(csv.DictReader(line for line in fh if not line.startswith("#")))
    except OSError as exc:
        raise HandSpecError(f"{path}: cannot read layout: {exc}") from exc
    if len(rows) != N_TAXELS:
        raise HandSpecError(f"{path}: expected {N_TAXELS} taxel rows, found {len(rows)}")
    seen: dict[int, int] = {}
    recs = [None] * N_TAXELS
    for line_no, r in enumerate(rows, start=1):
        where = f"{path}: taxel row {line_no}"
        try:
            i = int(r["server_index"])
            vals = {k: float(r[k]) for k in ("x_m", "y_m", "z_m", "normal_x", "normal_y", "normal_z",
                                             "shear_x_x", "shear_x_y", "shear_x_z", "shear_y_x", "shear_y_y",
                                             "shear_y_z")}
            taxel, row, col = int(r["taxel"]), int(r["row"]), int(r["col"])
        except (KeyError, TypeError, ValueError) as exc:
            raise HandSpecError(f"{where}: missing or non-numeric field ({exc})") from exc
        if not 0 <= i < N_TAXELS:
            raise HandSpecError(f"{where}: server_index {i} outside 0..367")
        if i in seen:
            raise HandSpecError(f"{where}: duplicate server_index {i} (also row {seen[i]})")
        seen[i] = line_no
        if r["module_type"] not in MODULE_TYPES:
            raise HandSpecError(f"{where}: unknown module_type {r['module_type']!r}")
        if links is not None and r["link"] not in links:
            raise HandSpecError(f"{where}: link {r['link']!r} is not in the URDF")
        if not all(math.isfinite(v) for v in vals.values()):
            raise HandSpecError(f"{where}: non-finite position or frame")
        recs[i] = (r, vals, taxel, row, col)
    mids = [rec[0]["module_id"] for rec in recs]
    modules = tuple(dict.fromkeys(mids))
    module_indices = {}
    for m in modules:
        idx = np.array([i for i in range(N_TAXELS) if mids[i] == m])
        mtype = recs[idx[0]][0]["module_type"]
        nums = sorted(recs[i][2] for i in idx)
        if nums != list(range(1, MODULE_TYPES[mtype] + 1)):
            raise HandSpecError(f"{path}: module {m} ({mtype}) has taxels {nums[:5]}..., expected 1..{MODULE_TYPES[mtype]}")
        module_indices[m] = idx[np.argsort([recs[i][2] for i in idx])]

    def arr(*keys):
        return np.array([[recs[i][1][k] for k in keys] for i in range(N_TAXELS)])

    normal = arr("normal_x", "normal_y", "normal_z")
    sx = arr("shear_x_x", "shear_x_y", "shear_x_z")
    sy = arr("shear_y_x", "shear_y_y", "shear_y_z")
    frames = np.stack([sx, sy, normal], axis=-1)
    err = np.abs(np.einsum("nji,njk->nik", frames, frames) - np.eye(3)).max(axis=(1, 2))
    if err.max() > 1e-3:
        raise HandSpecError(f"{path}: taxel frame of server_index {int(err.argmax())} is not orthonormal")
    return TaxelLayout(
        source=Path(path),
        module_id=np.array(mids), module_type=np.array([rec[0]["module_type"] for rec in recs]),
        finger=np.array([rec[0]["finger"] for rec in recs]), link=np.array([rec[0]["link"] for rec in recs]),
        taxel=np.array([rec[2] for rec in recs]), row=np.array([rec[3] for rec in recs]),
        col=np.array([rec[4] for rec in recs]), pos_m=arr("x_m", "y_m", "z_m"), normal=normal, shear_x=sx,
        shear_y=sy, modules=modules, module_indices=module_indices,
    )


def load_tokens(path: Path, dead_modules: tuple[str, ...] | None = None) -> TokenMap:
    """Read ``uskin_tokens.toml``; ``dead_modules`` overrides the file's mask."""
    try:
        data = tomllib.loads(Path(path).read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise HandSpecError(f"{path}: cannot parse token map: {exc}") from exc
    toks = data.get("token", [])
    if len(toks) != N_TOKENS:
        raise HandSpecError(f"{path}: expected {N_TOKENS} [[token]] entries, found {len(toks)}")
    index = np.zeros((N_TOKENS, 16), dtype=np.int64)
    for k, t in enumerate(toks):
        grid = np.asarray(t.get("grid", []))
        if grid.shape != (4, 4):
            raise HandSpecError(f"{path}: token {k} ({t.get('name')!r}): grid must be 4x4, got {grid.shape}")
        if grid.min() < 0 or grid.max() >= N_TAXELS:
            raise HandSpecError(f"{path}: token {k} ({t.get('name')!r}): server index outside 0..367")
        index[k] = grid.reshape(-1)
    dead = tuple(data.get("dead_modules", [])) if dead_modules is None else tuple(dead_modules)
    mids = tuple(str(t["module_id"]) for t in toks)
    unknown = set(dead) - set(mids)
    if unknown:
        raise HandSpecError(f"{path}: dead_modules {sorted(unknown)} name no token's module")
    return TokenMap(source=Path(path), names=tuple(t["name"] for t in toks), module_ids=mids, index=index,
                    alive=np.array([m not in dead for m in mids]), dead_modules=dead)


def load_hand(variant: str = "uskin_4mm", layout: str = "xela_models", urdf_path: Path | None = None,
              layout_path: Path | None = None, tokens_path: Path | None = None,
              dead_modules: tuple[str, ...] | None = None) -> HandSpec:
    """Load the hand.

    variant: ``uskin_4mm`` (shipped default, finger base +4 mm), ``uskin_2p5mm`` (ahrcpcpn.urdf) or
    ``uskin_4mm_left`` (a left hand: the right one mirrored; its layout defaults to ``left``).
    layout: ``xela_models`` (default palm numbering), ``r2c`` (palm rotated 180°) or ``left``.
    Explicit paths override the packaged files.
    """
    udir = asset_dir("urdf")
    if urdf_path is None:
        if variant not in VARIANT_FILES:
            raise HandSpecError(f"unknown hand variant {variant!r}; expected one of {sorted(VARIANT_FILES)}")
        urdf_path = udir / VARIANT_FILES[variant]
    if layout_path is None:
        if variant.endswith("_left") and layout == "xela_models":
            layout = "left"
        if layout not in LAYOUTS:
            raise HandSpecError(f"unknown taxel layout {layout!r}; expected one of {sorted(LAYOUTS)}")
        layout_path = udir / LAYOUTS[layout]
    tokens_path = tokens_path or udir / "uskin_tokens.toml"
    return _load_cached(Path(urdf_path), Path(layout_path), Path(tokens_path), dead_modules)


@lru_cache(maxsize=8)
def _load_cached(urdf_path: Path, layout_path: Path, tokens_path: Path, dead_modules) -> HandSpec:
    joints, links = _parse_urdf(urdf_path)
    names = tuple(f"joint_{i}.0" for i in range(N_JOINTS))
    for n in names:
        if n not in joints or joints[n]["type"] != "revolute":
            raise HandSpecError(f"{urdf_path}: revolute joint {n!r} missing")
    lay = load_layout(layout_path, links)
    toks = load_tokens(tokens_path, dead_modules)
    root = ET.parse(urdf_path).getroot()
    return HandSpec(
        urdf_path=urdf_path, variant=root.get("twin_variant", "custom"), joint_names=names,
        lower_rad=np.array([joints[n]["lower"] for n in names]), upper_rad=np.array([joints[n]["upper"] for n in names]),
        torque_limit_Nm=np.array([joints[n]["effort"] for n in names]), kp=KP.copy(), kd=KD.copy(),
        home_rad=np.clip(np.radians(HOME_POSE_DEG), [joints[n]["lower"] for n in names],
                         [joints[n]["upper"] for n in names]),
        links=tuple(sorted(links)), layout=lay, tokens=toks,
    )
