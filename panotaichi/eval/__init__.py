"""Scoring: trajectory, image, depth and panoptic metrics (metrics.py) and the run report (report.py)."""
