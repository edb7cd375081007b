"""calibrefine: automatic targetless LiDAR-camera calibration (CalibRefine) over ROS logs."""

__version__ = "0.3.9"
