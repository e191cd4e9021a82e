"""Backbones, the BANet head and the depth-estimation task."""
