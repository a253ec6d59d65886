"""twin: a PyBullet digital twin of the Allegro Hand v4 with XELA uSkin tactile sensors."""
__version__ = "0.1.0"
