"""Raw-PyBullet hand scenes for the tactile tests."""
from __future__ import annotations

import pybullet as p
import pytest

from twin.tactile.field import ContactField
from twin.tactile.scenes import make_hand_scene


@pytest.fixture()
def rigid_scene(hand):
    sc = make_hand_scene(hand)
    yield sc
    p.disconnect(physicsClientId=sc.client_id)


@pytest.fixture()
def field(rigid_scene, hand):
    return ContactField(rigid_scene.client_id, rigid_scene.hand_id, rigid_scene.link_index, hand)
