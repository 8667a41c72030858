"""The synthetic town: a procedurally built town rendered as exact stereo sequences.

`generate` writes towns in KITTI layout with depth, GPS and place truth; the other modules
are its parts (config, town geometry, textures, route, renderer, GPS, place truth).
"""
