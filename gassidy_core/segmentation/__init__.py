"""Instance segmentation sources behind one interface (see base.py)."""
