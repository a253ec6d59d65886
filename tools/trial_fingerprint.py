"""SHA-256 fingerprint of a trial file's deterministic content (arrays and metadata).

Reads the HDF5 file with h5py only, so the fingerprint does not depend on the layout of the
``twin`` package that wrote the file. Compared (in this order, each name with its bytes):

* every dataset except ``/wall_time_s`` (the host clock at each tick): its path, dtype, shape
  and raw C-order bytes;
* every attribute of every group and dataset except ``created_utc`` (wall-clock time),
  ``twin_version`` and the checksums that cover them (``attrs_crc32``): path, name and value
  (JSON-valued attributes are parsed and re-serialised with sorted keys), ``extra_json`` without
  its ``controller_config``: the controller's settings as recorded (their layout may change while
  the trial stays the same; what they do shows in the arrays and in the decision log).

The HDF5 container bytes (chunk layout, user-block seal, creation time) are not compared.

Usage::

    python tools/trial_fingerprint.py TRIAL.h5 [...]    # one "sha256  path" line per file
"""
from __future__ import annotations

import hashlib
import json
import sys

import h5py
import numpy as np

SKIP_DATASETS = {"/wall_time_s"}
SKIP_ATTRS = {"created_utc", "twin_version", "attrs_crc32"}
SKIP_EXTRA = {"controller_config"}  # keys of the root's extra_json left out


def _attr_text(key: str, value) -> str:
    if isinstance(value, bytes):
        value = value.decode("utf-8")
    if isinstance(value, str):
        try:
            data = json.loads(value)
        except ValueError:
            return value
        if key == "extra_json" and isinstance(data, dict):
            data = {k: v for k, v in data.items() if k not in SKIP_EXTRA}
        return json.dumps(data, sort_keys=True)
    arr = np.asarray(value)
    return f"{arr.dtype.str}{arr.shape}{arr.tobytes().hex()}"


def fingerprint(path) -> str:
    """The SHA-256 (hex) of the trial's deterministic content, as described in the module doc."""
    h = hashlib.sha256()
    with h5py.File(path, "r") as f:
        items: list[tuple[str, object]] = [("/", f)]
        f.visititems(lambda name, obj: items.append(("/" + name, obj)))
        for name, obj in sorted(items, key=lambda t: t[0]):
            if isinstance(obj, h5py.Dataset) and name not in SKIP_DATASETS:
                data = np.ascontiguousarray(obj[()])
                h.update(f"D {name} {data.dtype.str} {data.shape}\n".encode())
                h.update(data.tobytes())
            for key in sorted(obj.attrs):
                if key not in SKIP_ATTRS:
                    h.update(f"A {name} {key} {_attr_text(key, obj.attrs[key])}\n".encode())
    return h.hexdigest()


def main(argv: list[str]) -> int:
    for p in argv:
        print(f"{fingerprint(p)}  {p}")
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
