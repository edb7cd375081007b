"""Planar geometry: homographies LiDAR ground (x, y) -> pixels (u, v), sampling and matching."""
