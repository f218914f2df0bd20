"""Scenes: obstacle sets (spheres, boxes, cylinders) and their samplers; racing gates."""
