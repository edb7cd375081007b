"""Input/output: bags, point clouds, images and work-directory artifacts."""
