"""The lowest layer: errors, SE(3) algebra, camera models, pose-file formats, atomic output.

Every other package imports from here and this package imports none of them. It holds what
`sequences`, `vo_frontend`, `appearance` and `backend` all need once: the exception root, the
pose algebra and the camera models, so that those packages stay independent of each other.
"""

__version__ = "0.1.0"
