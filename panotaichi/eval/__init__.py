"""Scoring: trajectory (trajectory.py), image and depth (image.py) and panoptic (panoptic.py)
metrics, and the run report (report.py)."""
