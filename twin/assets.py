"""Find the data folders (``urdf/``, ``objects/``, ``calibration/``, ``training/``).

A source checkout reads them at the repository root; an installed wheel carries
them as the package ``twin._assets`` (see ``setup.py``).
"""
from __future__ import annotations

from importlib import resources
from pathlib import Path

ASSET_KINDS = ("urdf", "objects", "calibration", "training")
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
