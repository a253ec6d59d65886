"""Sizes of the Allegro Hand v4 + XELA uSkin XR23AHRCPP (defined here once; ``twin.hand`` re-exports them)."""
from __future__ import annotations

N_JOINTS = 16
N_TAXELS = 368
N_TOKENS = 19
TOKEN_DIM = 48  # 4x4 taxels x 3 axes
FINGERS = ("index", "middle", "ring", "thumb")  # joints 0-3, 4-7, 8-11, 12-15
