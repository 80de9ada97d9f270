"""Gassidy: dynamic-scene RGB-D SLAM on 3D Gaussian Splatting (the SLAM library; no viewer code)."""

__version__ = "0.1.0"
