"""The same seeds give the same trial files: `twin run --backend sim` against recorded fingerprints.

Each case runs the README's main command on a short episode (a rigid and a soft object, seed 0,
the scripted demonstrator) and compares ``tools/trial_fingerprint.py`` of the trial file with the
SHA-256 recorded for it: every array but the host clock, every attribute but the creation time and
the version, the demonstrator's decision log but not its settings as recorded (see that script). A
change that moves one bit of physics, tactile emulation, demonstrator or file content fails here; if the change is meant to alter behaviour, record the new
fingerprints (``python tools/trial_fingerprint.py TRIAL.h5``) and say why in the commit.

Floating point can differ between CPUs and library builds, so the fingerprints hold for the
platform they were recorded on (``PLATFORM``); elsewhere the test is skipped, naming the difference.
Within it, the CPU matters too (NumPy and the compiled kernels use the vector units it has): each
recording names its CPU (LLVM's host CPU name). On a CPU that has a recording the trial must match
that one; on another x86_64 CPU it must match one of the recordings. The first recording did not
name its CPU; ``znver4`` (AMD Zen 4, AVX-512) gives other bits for the same trial.
"""
from __future__ import annotations

import importlib.metadata
import importlib.util
import platform
import sys
from pathlib import Path

import numpy as np
import pytest

TOOLS = Path(__file__).resolve().parents[1] / "tools"

# (numpy, pybullet, machine, python) of the recording
PLATFORM = ("2.4.6", "3.2.7", "x86_64", "3.11")
CASES = {"corrugated_box": ["--ticks", "200"], "sponge": ["--ticks", "100", "--no-eval"]}
# CPU (llvmlite.binding.get_host_cpu_name(); "" = not recorded) -> case -> SHA-256 of the trial file
FINGERPRINTS = {
    "": {"corrugated_box": "5c23b7a0d377634265ac62e069bd89687db07f1ef4adcdc2d781b38c4349e73e",
         "sponge": "efe65845603b7417ef7c590a721f4a67cc6069efbad5ae8e1d170ab6538f7025"},
    "znver4": {"corrugated_box": "2d8872aa0a27f0448d88253b24eaf8a0f042cc7c8f4476f305dce1911c2aca5d",
               "sponge": "ec41a79bd360cb0802235faaf2404c878bcebd5d693faf9f25bebe8e7bef28f5"},
}


def _fingerprint(path: Path) -> str:
    spec = importlib.util.spec_from_file_location("trial_fingerprint", TOOLS / "trial_fingerprint.py")
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod.fingerprint(path)


def _platform() -> tuple[str, ...]:
    return (np.__version__, importlib.metadata.version("pybullet"), platform.machine(),
            f"{sys.version_info[0]}.{sys.version_info[1]}")


@pytest.mark.parametrize("obj,kernel", [(obj, "numba") for obj in sorted(CASES)] + [("corrugated_box", "numpy")])
def test_a_sim_trial_is_bit_identical_to_its_recording(obj, kernel, tmp_path, twin_cli, monkeypatch):
    """Both tactile paths (the compiled kernels and the NumPy reference) write the same file."""
    monkeypatch.setenv("TWIN_TACTILE_KERNEL", kernel)
    if _platform() != PLATFORM:
        pytest.skip(f"fingerprints recorded with (numpy, pybullet, machine, python) = {PLATFORM}, "
                    f"this is {_platform()}")
    import llvmlite.binding

    cpu = llvmlite.binding.get_host_cpu_name()
    expected = {FINGERPRINTS[cpu][obj]} if cpu in FINGERPRINTS else {fp[obj] for fp in FINGERPRINTS.values()}
    out = tmp_path / f"{obj}.h5"
    twin_cli("run", "--backend", "sim", "--object", obj, "--seed", "0", *CASES[obj], "--out", str(out), cwd=tmp_path)
    assert _fingerprint(out) in expected, f"CPU {cpu!r}"
