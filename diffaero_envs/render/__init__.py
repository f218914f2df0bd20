"""Frames for humans: rgb_array chase-camera renders, depth and LiDAR images."""
