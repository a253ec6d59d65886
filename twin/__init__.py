"""twin: a PyBullet digital twin of the Allegro Hand v4 with XELA uSkin tactile sensors."""
__version__ = "0.1.0"

from twin.stdio import quiet_pybullet_import as _quiet_pybullet_import

_quiet_pybullet_import()  # `import pybullet` anywhere in twin prints no build banner (TWIN_VERBOSE=1 shows it)
