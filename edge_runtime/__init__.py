"""edge-runtime: a runtime safety shield and edge scheduler for VLA-driven arms."""

__version__ = "0.1.0"
