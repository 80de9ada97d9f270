"""Gassidy applications: the headless CLI and the viser viewer."""
