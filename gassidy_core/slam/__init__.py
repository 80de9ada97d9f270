"""The SLAM core (docs/design.md §4–§5): losses, tracking with rendering loss flows, the dynamic-object
decision and its lifecycle table, keyframes, mapping and the per-frame loop.

Import the modules directly (``from gassidy_core.slam.dynamics import classify``); this
package file re-exports nothing so that importing one module does not pull in the others.
"""
