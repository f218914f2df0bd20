"""Sensors: batched ray caster, depth camera, LiDAR, relative-position sensor, IMU."""
