"""fitngp: 6-DoF poses of known objects from a wrist-camera scan, a radiance field and the Fit-NGP fit."""

__version__ = "0.1.0"
