"""Offline refinement of keyframe poses with pycolmap (the only place pycolmap is used).

    refine_stereo_keyframes(T_w_c, features, segments, loop_pairs, camera, config)

builds tracks from the VO's keyframe features (`tracks`), a pycolmap reconstruction with a
fixed-baseline stereo rig, triangulates from the given poses and bundle-adjusts (`colmap`).
"""

from backend.refine.colmap import RefineResult, refine_stereo_keyframes
from backend.refine.config import RefineConfig
from backend.refine.tracks import KeyframeFeatures, TrackConfig, Tracks, build_tracks

__all__ = ["KeyframeFeatures", "RefineConfig", "RefineResult", "TrackConfig", "Tracks",
           "build_tracks", "refine_stereo_keyframes"]
