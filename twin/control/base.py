"""The `Controller` protocol: observation in, leader joint targets out. Never imports PyBullet."""
from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np

from twin.core.observation import Observation


@runtime_checkable
class Controller(Protocol):
    """A controller for the 20 Hz loop.

    ``reset()`` is called once before the first tick of an episode (``info`` carries the
    backend's metadata: object, orientation, seed... when known); ``act(obs)`` returns the
    (16,) leader joint targets in rad for the next tick.

    Two optional attributes end up in the trial file (``meta.extra``): ``config``, a dataclass of
    the controller's settings (``controller_config``), and ``log``, a list of its decisions as
    ``(tick, phase, note)`` (``controller_log``). A third, ``label_rad``, read after each ``act``, is the
    (16,) rad command the controller meant when it sent that one with noise added (a demonstrator
    collecting recovery data); the trial keeps it as ``leader_label_rad``, the imitation target.
    """

    name: str

    def reset(self, info: dict[str, Any] | None = None) -> None: ...

    def act(self, obs: Observation) -> np.ndarray: ...
