"""The contracts every layer shares: hand sizes, observations, poses and the trial file format.

Nothing here imports another ``twin`` package except ``twin.config`` (and PyBullet never):
``twin.core`` sits at the bottom of the import graph (see docs/DESIGN.md).
"""
from twin.core.constants import FINGERS, N_JOINTS, N_TAXELS, N_TOKENS, TOKEN_DIM
from twin.core.observation import Contact, Observation, PrivilegedState

__all__ = ["Contact", "FINGERS", "N_JOINTS", "N_TAXELS", "N_TOKENS", "Observation", "PrivilegedState", "TOKEN_DIM"]
