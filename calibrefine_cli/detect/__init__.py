"""Per-frame object detection in the camera (boxes) and the LiDAR (clusters)."""
