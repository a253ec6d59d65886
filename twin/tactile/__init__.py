"""twin.tactile: uSkin emulation (contact field + transducer), sensor timing, xela_server frames."""
from twin.tactile.field import BodyRef, ContactField, FieldParams
from twin.tactile.sensor import SimTactileSensor, TactileSample, world_bodies
from twin.tactile.transducer import (CalibrationError, Transducer, TransducerParams, fit_baseline, fit_sensitivity,
                                     load_baseline, load_transducer)
from twin.tactile.xela import FrameError, XelaFrame, parse_frame, serialize_frame

__all__ = ["BodyRef", "ContactField", "FieldParams", "SimTactileSensor", "TactileSample", "world_bodies",
           "CalibrationError", "Transducer", "TransducerParams", "fit_baseline", "fit_sensitivity", "load_baseline",
           "load_transducer", "FrameError", "XelaFrame", "parse_frame", "serialize_frame"]
