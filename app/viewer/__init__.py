"""`gassidy-viewer`: the live viser viewer (docs/design.md §8). Entry point: :func:`main`.

Modules: ``cli`` (arguments, main), ``session`` (the SLAM thread, RunControl, restart),
``history`` (the event inbox and the bounded per-frame history), ``views`` (panel
content as plain data), ``panels`` (the GUI), ``scene`` (3D), ``export`` (the export
buttons), ``live`` (the server and the update thread tying them together).
"""
from app.viewer.cli import main

__all__ = ["main"]
