"""Datasets: everything the SLAM core consumes arrives as :class:`Frame` objects."""

from gassidy_core.data.frame import Frame

__all__ = ["Frame"]
