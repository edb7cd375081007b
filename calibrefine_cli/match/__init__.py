"""Matching camera and LiDAR objects: label-free bootstrap and the Common Feature Discriminator."""
