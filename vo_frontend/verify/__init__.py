"""Geometric verification of a place match between two keyframes.

FAB-MAP proposes "keyframe b (the query) shows the place of keyframe a (the match)"; this
module checks the claim with geometry and, when it holds, measures the relative pose that the
pose graph uses as a loop edge (a = match, b = query, T_a_b = pose of the query's cam0 in the
match's cam0 frame, so that ``p_in_a = T_a_b @ p_in_b``).

Stereo keyframes (both with `points_c`): forward and reverse PnP RANSAC, which must agree,
then a joint two-view stereo bundle adjustment whose Hessian gives the information
(`vo_frontend.verify.stereo`). Monocular keyframes: an essential matrix (or, for a dominant
plane, a homography) refined on the Sampson error, the translation's scale left free
(`vo_frontend.verify.mono`); with the keyframes' landmarks, a Sim(3) fit whose scale corrects
the monocular drift (`vo_frontend.verify.sim3`).

Information matrices are 6x6 in GTSAM order (rotation rad, then translation m) for the right
perturbation T_a_b * Exp(xi), the convention of `vo_frontend.keyframes`.

Modules: `core` (the config, the result record and the checks all verifiers share), `stereo`,
`mono` and `sim3` (one verifier each); this package's `verify` picks stereo or mono.
"""

from __future__ import annotations

import numpy as np

from fabslam.core.camera import PinholeCamera, StereoCamera
from vo_frontend.keyframes import Keyframe
from vo_frontend.verify.core import ACCEPTED_REASON, Verification, VerifyConfig
from vo_frontend.verify.mono import verify_mono
from vo_frontend.verify.sim3 import verify_sim3
from vo_frontend.verify.stereo import verify_stereo


def verify(
    query: Keyframe,
    match: Keyframe,
    camera: PinholeCamera | StereoCamera,
    config: VerifyConfig | None = None,
    rng: np.random.Generator | None = None,
) -> Verification:
    """Verify with the stereo path when both keyframes have depth and the camera is stereo,
    else with the monocular path (see `verify_stereo`, `verify_mono`)."""
    if (
        isinstance(camera, StereoCamera)
        and query.points_c is not None
        and match.points_c is not None
    ):
        return verify_stereo(query, match, camera, config, rng)
    return verify_mono(query, match, camera, config, rng)


__all__ = [
    "ACCEPTED_REASON",
    "Verification",
    "VerifyConfig",
    "verify",
    "verify_mono",
    "verify_sim3",
    "verify_stereo",
]
