"""The hand model: joints, limits, gains, taxel layout and token map (reads ``urdf/``)."""
from twin.hand.spec import (
    FINGER_JOINTS,
    FINGERS,
    N_JOINTS,
    N_TAXELS,
    N_TOKENS,
    TOKEN_DIM,
    HandSpec,
    HandSpecError,
    TaxelLayout,
    TokenMap,
    load_hand,
    load_layout,
    load_tokens,
)

__all__ = ["FINGER_JOINTS", "FINGERS", "N_JOINTS", "N_TAXELS", "N_TOKENS", "TOKEN_DIM", "HandSpec", "HandSpecError",
           "TaxelLayout", "TokenMap", "load_hand", "load_layout", "load_tokens"]
