"""Calibration stages: coarse homography, the paper's iterative refinement, attention refinement."""
