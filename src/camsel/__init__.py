"""camsel: distributed camera-association simulation for optical motion capture (shared kernel)."""

__version__ = "0.1.0"
