"""Packaging glue: ship the repository's data folders inside the wheel.

The data lives at the repository root (``urdf/``, ``objects/``, ``calibration/``,
``training/``, ``policies/``) so a source checkout reads it in place; a wheel carries the same
files as the package ``twin._assets`` (see :mod:`twin.assets`).
"""
from pathlib import Path

from setuptools import find_packages, setup

ROOT = Path(__file__).parent
ASSET_DIRS = ["urdf", "objects", "calibration", "training", "policies"]

packages = find_packages(include=["twin", "twin.*"])
package_dir = {}
package_data = {}
for top in ASSET_DIRS:
    for sub in [ROOT / top, *sorted(p for p in (ROOT / top).rglob("*") if p.is_dir())]:
        if "__pycache__" in sub.parts:
            continue
        rel = sub.relative_to(ROOT)
        name = "twin._assets." + ".".join(rel.parts)
        packages.append(name)
        package_dir[name] = str(rel)
        package_data[name] = ["*"]

setup(packages=packages, package_dir=package_dir, package_data=package_data)
