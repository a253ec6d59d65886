"""twin.tactile: uSkin emulation (contact field + transducer), sensor timing, xela_server frames.

Names are imported lazily, so ``twin.tactile.xela`` (used by the real backend) and the transducer
load without PyBullet; the contact field and the sim sensor import it when first used.
"""
from __future__ import annotations

import importlib

_EXPORTS = {
    "BodyRef": "field", "ContactField": "field", "FieldParams": "field",
    "SimTactileSensor": "sensor", "TactileSample": "sensor", "world_bodies": "sensor",
    "CalibrationError": "transducer", "Transducer": "transducer", "TransducerParams": "transducer",
    "fit_baseline": "transducer", "fit_sensitivity": "transducer", "load_baseline": "transducer",
    "load_transducer": "transducer",
    "FrameError": "xela", "XelaFrame": "xela", "parse_frame": "xela", "serialize_frame": "xela",
}
__all__ = list(_EXPORTS)


def __getattr__(name: str):
    if name in _EXPORTS:
        return getattr(importlib.import_module(f"twin.tactile.{_EXPORTS[name]}"), name)
    raise AttributeError(f"module 'twin.tactile' has no attribute {name!r}")
