"""ctrnetx: markerless camera-to-robot calibration (CtRNet-X) for any URDF robot."""

__version__ = "0.1.0"
