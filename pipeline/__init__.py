"""stereo-distance: how far people are from a stereo camera."""

__version__ = "0.1.0"
