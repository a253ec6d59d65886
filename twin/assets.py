"""Find the data folders (``urdf/``, ``objects/``, ``calibration/``, ``training/``, ``policies/``).

A source checkout reads them at the repository root; an installed wheel carries
them as the package ``twin._assets`` (see ``setup.py``). The TOML configs of ``training/``,
``objects/`` and ``calibration/`` are also found by name (:func:`find_config`: ``vit_lstm``,
``vit_lstm.toml`` or ``training/vit_lstm.toml``), so the commands in the docs work outside the
checkout; ``twin configs`` lists them and where they live.
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path

ASSET_KINDS = ("urdf", "objects", "calibration", "training", "policies")
DEFAULT_POLICY = "vit_lstm_sim"  # policies/<name>/policy.pt: `--controller policy` without --checkpoint
_REPO_ROOT = Path(__file__).resolve().parent.parent


def asset_dir(kind: str) -> Path:
    """Directory of one asset kind, e.g. ``asset_dir("urdf")``."""
    if kind not in ASSET_KINDS:
        raise ValueError(f"unknown asset kind {kind!r}; expected one of {ASSET_KINDS}")
    local = _REPO_ROOT / kind
    if local.is_dir() and (_REPO_ROOT / "pyproject.toml").is_file():
        return local
    try:
        installed = Path(str(resources.files("twin._assets") / kind))
    except ModuleNotFoundError as exc:  # pragma: no cover - broken install
        raise FileNotFoundError(f"twin assets {kind!r} not found (no checkout, no twin._assets)") from exc
    if not installed.is_dir():
        raise FileNotFoundError(f"twin assets {kind!r} not found at {installed}")
    return installed


def asset_path(kind: str, name: str) -> Path:
    """Path of one asset file; raises FileNotFoundError naming it when missing."""
    path = asset_dir(kind) / name
    if not path.exists():
        raise FileNotFoundError(f"asset {kind}/{name} not found at {path}")
    return path


CONFIG_KINDS = ("training", "objects", "calibration")  # kinds whose TOML files are chosen by name


def list_configs(kind: str) -> list[str]:
    """Names (file stems) of the shipped TOML configs of one kind, sorted, e.g. ``["lstm_only", ...]``."""
    return sorted(p.stem for p in asset_dir(kind).glob("*.toml"))


def shipped_config(kind: str, name_or_path: str | Path) -> Path | None:
    """The shipped config that ``name_or_path`` names -- ``"vit_lstm"``, ``"vit_lstm.toml"`` or
    ``"training/vit_lstm.toml"`` for kind ``training`` -- or None when it names none."""
    rel = Path(name_or_path)
    if rel.is_absolute() or ".." in rel.parts:
        return None
    if len(rel.parts) > 1 and rel.parts[0] == kind:
        rel = Path(*rel.parts[1:])
    if len(rel.parts) != 1:
        return None
    path = asset_dir(kind) / (rel.name if rel.suffix == ".toml" else rel.name + ".toml")
    return path if path.is_file() else None


def find_config(kind: str, name_or_path: str | Path) -> Path:
    """A config file given by path or by shipped name: an existing file wins, else the shipped config of
    that name (:func:`shipped_config`), from a checkout or an installed wheel alike. FileNotFoundError
    names the argument, the shipped names and where they live."""
    path = Path(name_or_path).expanduser()
    if path.is_file():
        return path
    shipped = shipped_config(kind, name_or_path)
    if shipped is not None:
        return shipped
    raise FileNotFoundError(f"{name_or_path}: no such file, and no shipped {kind} config of that name "
                            f"(shipped: {', '.join(list_configs(kind))}; in {asset_dir(kind)})")


def shipped_policy(name: str = DEFAULT_POLICY) -> Path:
    """``policies/<name>/policy.pt`` (an exported policy: fp16 weights, model.json, normalizer.json,
    card.json); FileNotFoundError naming it when it is not shipped."""
    return asset_path("policies", f"{name}/policy.pt")
