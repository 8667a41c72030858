"""Geometric verification: synthetic scenes with known relative pose, rejections, real frames."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import need

from fabslam.core.camera import PinholeCamera, StereoCamera
from fabslam.core.errors import ConfigError, FabslamError
from fabslam.core.geometry import inverse, make_pose, rotation_angle, so3_exp, so3_log
from sequences import open_sequence
from vo_frontend.keyframes import Keyframe
from vo_frontend.stereo import StereoVO
from vo_frontend.verify import (
    Verification,
    VerifyConfig,
    verify,
    verify_mono,
    verify_stereo,
)

# KITTI-like rig.
CAM = StereoCamera(PinholeCamera(707.0, 707.0, 601.9, 183.1, 1226, 370), 0.537)
NOISE_PX = 0.3
# The information is computed with the simulated noise, so it can be compared to Monte Carlo.
CFG = VerifyConfig(sigma_px=NOISE_PX)
# Match keyframe a at the origin; the query b 2.5 m ahead, 0.6 m right, yawed and pitched.
T_A_B = make_pose(so3_exp(np.array([0.02, 0.12, -0.01])), np.array([0.6, 0.05, 2.5]))


def _descriptors(rng: np.random.Generator, n: int) -> np.ndarray:
    return rng.integers(0, 256, size=(n, 32), dtype=np.uint8)


def _flip_bits(rng: np.random.Generator, des: np.ndarray, bits: int) -> np.ndarray:
    """Copy with `bits` random bits flipped per row (viewpoint change on a real descriptor)."""
    out = np.unpackbits(des, axis=1)
    for row in out:
        idx = rng.choice(256, bits, replace=False)
        row[idx] ^= 1
    return np.packbits(out, axis=1)


def _observe(
    rng: np.random.Generator, p_c: np.ndarray, cam: StereoCamera, noise: float
) -> tuple[np.ndarray, np.ndarray]:
    """Noisy left pixels and stereo-triangulated points of (N, 3) camera-frame points."""
    uv = (cam.left.project(p_c) + rng.normal(0.0, noise, (len(p_c), 2))).astype(np.float32)
    u_right = cam.left.project(p_c - [cam.baseline_m, 0.0, 0.0])[:, 0]
    u_right += rng.normal(0.0, noise, len(p_c))
    return uv, cam.left.backproject(uv, cam.fb / (uv[:, 0] - u_right))


def _visible(p_c: np.ndarray, cam: PinholeCamera, margin: float = 5.0) -> np.ndarray:
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = cam.project(p_c)
    return ((p_c[:, 2] > 1.0) & (uv[:, 0] > margin) & (uv[:, 0] < cam.width - margin)
            & (uv[:, 1] > margin) & (uv[:, 1] < cam.height - margin))


def _scene(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) points in frame a visible from both a and b (street-like: wide, shallow)."""
    pts = np.empty((0, 3))
    while len(pts) < n:
        p = np.column_stack([rng.uniform(-18, 18, 4 * n), rng.uniform(-4, 2.0, 4 * n),
                             rng.uniform(4.0, 35.0, 4 * n)])
        p_b = p @ T_A_B[:3, :3] - T_A_B[:3, :3].T @ T_A_B[:3, 3]
        pts = np.concatenate([pts, p[_visible(p, CAM.left) & _visible(p_b, CAM.left)]])
    return pts[:n]


def _keyframe(kid: int, uv: np.ndarray, des: np.ndarray, p_c: np.ndarray | None) -> Keyframe:
    return Keyframe(kid, kid, float(kid), np.eye(4), 0, uv.astype(np.float32), des, p_c)


def _pair(
    rng: np.random.Generator,
    p_a: np.ndarray,
    n_distract: int = 150,
    noise: float = NOISE_PX,
    mono: bool = False,
) -> tuple[Keyframe, Keyframe]:
    """(query b, match a) keyframes observing the points p_a (frame a) plus distractors."""
    T_b_a = inverse(T_A_B)
    des = _descriptors(rng, len(p_a))
    uv_a, P_a = _observe(rng, p_a, CAM, noise)
    uv_b, P_b = _observe(rng, p_a @ T_b_a[:3, :3].T + T_b_a[:3, 3], CAM, noise)
    kfs = []
    for kid, uv, P, d in ((1, uv_b, P_b, _flip_bits(rng, des, 10)), (0, uv_a, P_a, des)):
        extra = np.column_stack([rng.uniform(0, CAM.left.width, n_distract),
                                 rng.uniform(0, CAM.left.height, n_distract)])
        extra_p = CAM.left.backproject(extra, rng.uniform(3, 40, n_distract))
        order = rng.permutation(len(uv) + n_distract)
        uv_all = np.concatenate([uv, extra])[order]
        des_all = np.concatenate([d, _descriptors(rng, n_distract)])[order]
        P_all = np.concatenate([P, extra_p])[order]
        P_all[rng.random(len(P_all)) < 0.1] = np.nan  # some features without stereo depth
        kfs.append(_keyframe(kid, uv_all, des_all, None if mono else P_all))
    return kfs[0], kfs[1]


def _pose_error(T_est: np.ndarray, T_true: np.ndarray) -> tuple[float, float]:
    d = inverse(T_true) @ T_est
    return float(np.linalg.norm(d[:3, 3])), float(np.degrees(rotation_angle(d[:3, :3])))


# ---- stereo ---------------------------------------------------------------------------------
def test_stereo_recovers_relative_pose_and_convention() -> None:
    rng = np.random.default_rng(1)
    query, match = _pair(rng, _scene(rng, 300))
    v = verify_stereo(query, match, CAM, CFG)
    assert v.accepted, v.reason
    assert v.reason == "ok" and (v.a, v.b) == (0, 1) and not v.scale_free
    assert v.inliers >= 250 and v.matches >= v.inliers
    dt, dr = _pose_error(v.T_a_b, T_A_B)
    assert dt < 0.01 and dr < 0.1
    assert 0.15 < v.rmse_px < 0.4
    # T_a_b maps query-frame points into the match frame: the query camera's centre is at
    # +2.5 m along a's optical axis (it drove forward), and b's 3-D points land on a's.
    assert v.T_a_b[2, 3] == pytest.approx(2.5, abs=0.01)
    p_b = np.array([[1.0, -0.5, 12.0]])
    p_a = p_b @ v.T_a_b[:3, :3].T + v.T_a_b[:3, 3]
    np.testing.assert_allclose(p_a, p_b @ T_A_B[:3, :3].T + T_A_B[:3, 3], atol=0.02)


def test_swapping_query_and_match_inverts_the_pose() -> None:
    rng = np.random.default_rng(2)
    query, match = _pair(rng, _scene(rng, 200))
    fwd = verify_stereo(query, match, CAM, CFG)
    back = verify_stereo(match, query, CAM, CFG)
    assert fwd.accepted and back.accepted
    assert (back.a, back.b) == (1, 0)
    dt, dr = _pose_error(fwd.T_a_b @ back.T_a_b, np.eye(4))
    assert dt < 0.01 and dr < 0.05


def test_stereo_is_deterministic_with_the_default_seed() -> None:
    rng = np.random.default_rng(3)
    query, match = _pair(rng, _scene(rng, 150))
    v1 = verify_stereo(query, match, CAM, CFG)
    v2 = verify_stereo(query, match, CAM, CFG)
    np.testing.assert_array_equal(v1.T_a_b, v2.T_a_b)
    assert v1.inliers == v2.inliers


@pytest.mark.slow
def test_stereo_information_matches_monte_carlo() -> None:
    rng = np.random.default_rng(4)
    p_a = _scene(rng, 120)
    errors, infos = [], []
    for _ in range(40):
        query, match = _pair(rng, p_a, n_distract=40)
        v = verify_stereo(query, match, CAM, CFG, rng)
        assert v.accepted, v.reason
        d = inverse(T_A_B) @ v.T_a_b  # right perturbation: T_est = T_true Exp(xi)
        errors.append(np.concatenate([so3_log(d[:3, :3]), d[:3, 3]]))
        infos.append(v.information)
    info = infos[0]
    np.testing.assert_allclose(info, info.T)
    assert np.linalg.eigvalsh(info).min() > 0
    predicted = np.sqrt(np.diag(np.linalg.inv(np.mean(infos, axis=0))))
    observed = np.std(np.array(errors), axis=0)
    ratio = observed / predicted
    # 40 draws estimate a sigma to ~11 % (measured ratios 0.93-1.09 over 100 draws).
    assert np.all((ratio > 0.6) & (ratio < 1.6)), ratio
    # Plausible magnitudes: millimetre-to-centimetre translation, hundredths of a degree.
    assert 1e-4 < predicted[3:].max() < 0.05
    assert np.degrees(predicted[:3].max()) < 0.1


def test_unrelated_keyframes_rejected_for_lack_of_matches() -> None:
    rng = np.random.default_rng(5)
    query, _ = _pair(rng, _scene(rng, 200))
    _, other = _pair(rng, _scene(rng, 200))
    v = verify_stereo(query, other, CAM, CFG)
    assert not v.accepted and v.T_a_b is None and v.information is None
    assert "too few matches" in v.reason and v.matches < 30


def test_aliased_descriptors_rejected_for_lack_of_inliers() -> None:
    """Descriptors that match but whose geometry is unrelated (shuffled 3-D points)."""
    rng = np.random.default_rng(6)
    query, match = _pair(rng, _scene(rng, 200))
    shuffled = Keyframe(0, 0, 0.0, np.eye(4), 0, match.keypoints, match.descriptors,
                        match.points_c[rng.permutation(len(match.points_c))])
    v = verify_stereo(query, shuffled, CAM, CFG)
    assert not v.accepted
    assert v.matches >= 150
    assert "inlier" in v.reason


def test_forward_backward_disagreement_rejected() -> None:
    """The query's 3-D points moved rigidly (as if triangulated elsewhere): forward PnP is
    right, reverse PnP finds another consistent pose."""
    rng = np.random.default_rng(7)
    query, match = _pair(rng, _scene(rng, 200))
    T_off = make_pose(so3_exp(np.array([0.0, 0.08, 0.0])), np.array([0.8, 0.0, 0.5]))
    moved = query.points_c @ T_off[:3, :3].T + T_off[:3, 3]
    bad = Keyframe(1, 1, 1.0, np.eye(4), 0, query.keypoints, query.descriptors, moved)
    v = verify_stereo(bad, match, CAM, CFG)
    assert not v.accepted
    assert v.reason.startswith("forward/backward pose disagree by")


def _patch_scene(rng: np.random.Generator, n: int) -> np.ndarray:
    """(n, 3) points in frame a that all project into one 90 x 50 px patch of image a."""
    uv = np.column_stack([rng.uniform(700, 790, n), rng.uniform(150, 200, n)])
    p_a = CAM.left.backproject(uv, rng.uniform(8.0, 14.0, n))
    p_b = p_a @ T_A_B[:3, :3] - T_A_B[:3, :3].T @ T_A_B[:3, 3]
    assert _visible(p_b, CAM.left).all()
    return p_a


def test_inliers_in_a_small_patch_rejected_by_spread() -> None:
    rng = np.random.default_rng(8)
    query, match = _pair(rng, _patch_scene(rng, 80))
    v = verify_stereo(query, match, CAM, CFG)
    assert not v.accepted
    assert v.reason.startswith("inliers spread over") and v.inliers >= 30
    loose = VerifyConfig(sigma_px=NOISE_PX, min_spread=0.0)
    assert verify_stereo(query, match, CAM, loose).accepted


def test_sanity_limits_reject_large_motion() -> None:
    rng = np.random.default_rng(9)
    query, match = _pair(rng, _scene(rng, 150))
    v = verify_stereo(query, match, CAM, VerifyConfig(sigma_px=NOISE_PX, max_translation_m=1.0))
    assert not v.accepted and "exceeds the limit 1.0 m" in v.reason
    v = verify_stereo(query, match, CAM, VerifyConfig(sigma_px=NOISE_PX, max_rotation_deg=2.0))
    assert not v.accepted and "exceeds the limit 2.0 deg" in v.reason


def test_stereo_needs_depth_and_a_stereo_camera() -> None:
    rng = np.random.default_rng(10)
    query, match = _pair(rng, _scene(rng, 50), mono=True)
    with pytest.raises(FabslamError, match="has no points_c"):
        verify_stereo(query, match, CAM, CFG)
    with pytest.raises(FabslamError, match="needs a StereoCamera"):
        verify_stereo(query, match, CAM.left, CFG)  # type: ignore[arg-type]


# ---- mono -----------------------------------------------------------------------------------
def test_mono_recovers_rotation_and_direction() -> None:
    rng = np.random.default_rng(11)
    query, match = _pair(rng, _scene(rng, 300), mono=True)
    v = verify_mono(query, match, CAM.left, CFG)
    assert v.accepted, v.reason
    assert v.scale_free and v.inliers >= 250
    R_err = np.degrees(rotation_angle(v.T_a_b[:3, :3].T @ T_A_B[:3, :3]))
    t_true = T_A_B[:3, 3] / np.linalg.norm(T_A_B[:3, 3])
    t_err = np.degrees(np.arccos(np.clip(v.T_a_b[:3, 3] @ t_true, -1, 1)))
    assert np.linalg.norm(v.T_a_b[:3, 3]) == pytest.approx(1.0)
    assert R_err < 0.5 and t_err < 0.5
    # No information along the translation direction, full rank elsewhere.
    d = np.concatenate([np.zeros(3), v.T_a_b[:3, :3].T @ v.T_a_b[:3, 3]])
    assert d @ v.information @ d < 1e-5
    ev = np.linalg.eigvalsh(v.information)
    assert ev[0] > 0 and ev[1] > 1e3


@pytest.mark.slow
def test_mono_information_matches_monte_carlo() -> None:
    rng = np.random.default_rng(15)
    p_a = _scene(rng, 120)
    T_unit = T_A_B.copy()
    T_unit[:3, 3] /= np.linalg.norm(T_unit[:3, 3])
    d = np.concatenate([np.zeros(3), T_unit[:3, :3].T @ T_unit[:3, 3]])
    keep = np.eye(6) - np.outer(d, d)  # the 5 observable directions
    errors, infos = [], []
    for _ in range(40):
        query, match = _pair(rng, p_a, n_distract=40, mono=True)
        v = verify_mono(query, match, CAM.left, CFG, rng)
        assert v.accepted, v.reason
        e = inverse(T_unit) @ v.T_a_b
        errors.append(np.concatenate([so3_log(e[:3, :3]), e[:3, 3]]))
        infos.append(v.information)
    errors = np.array(errors)
    assert np.abs(errors @ d).max() < 1e-4  # both unit norm: no error along the direction
    cov = np.linalg.pinv(keep @ np.mean(infos, axis=0) @ keep, rcond=1e-10, hermitian=True)
    ratio = np.std(errors @ keep, axis=0) / np.sqrt(np.diag(cov))
    # Measured 0.88-1.05 over 100 draws.
    assert np.all((ratio > 0.6) & (ratio < 1.6)), ratio


def test_mono_with_scale_makes_a_metric_edge() -> None:
    rng = np.random.default_rng(12)
    query, match = _pair(rng, _scene(rng, 200), mono=True)
    v = verify_mono(query, match, CAM.left, CFG)
    s = float(np.linalg.norm(T_A_B[:3, 3]))
    m = v.with_scale(s)
    dt, dr = _pose_error(m.T_a_b, T_A_B)
    assert dr < 0.5 and dt < 0.02 * s
    np.testing.assert_allclose(m.information[:3, :3], v.information[:3, :3])
    np.testing.assert_allclose(m.information[3:, 3:], v.information[3:, 3:] / s**2)
    with pytest.raises(FabslamError, match="scale-free"):
        verify_stereo(*_pair(rng, _scene(rng, 100)), CAM, CFG).with_scale(2.0)


def test_verify_dispatches_on_depth() -> None:
    rng = np.random.default_rng(13)
    stereo = verify(*_pair(rng, _scene(rng, 150)), CAM, CFG)
    mono = verify(*_pair(rng, _scene(rng, 150), mono=True), CAM, CFG)
    assert stereo.accepted and not stereo.scale_free
    assert mono.accepted and mono.scale_free


def _wall_pair(seed: int, off_plane: int) -> tuple[Keyframe, Keyframe]:
    """A wall 20 m ahead, facing the camera (300 points obeying one homography), plus
    `off_plane` street points elsewhere."""
    rng = np.random.default_rng(seed)
    uv = np.column_stack([rng.uniform(50, 1170, 300), rng.uniform(20, 350, 300)])
    p_a = CAM.left.backproject(uv, np.full(300, 20.0))
    if off_plane:
        p_a = np.concatenate([p_a, _scene(rng, off_plane)])
    p_b = p_a @ T_A_B[:3, :3] - T_A_B[:3, :3].T @ T_A_B[:3, 3]
    return _pair(rng, p_a[_visible(p_b, CAM.left)], mono=True)


@pytest.mark.parametrize("seed", [14, 15])
def test_mono_pure_plane_is_ambiguous(seed: int) -> None:
    # Every correspondence obeys one homography: two decompositions explain all of them.
    v = verify_mono(*_wall_pair(seed, 0), CAM.left, CFG)
    assert not v.accepted and v.reason.startswith("dominant plane")
    assert "ambiguous" in v.reason and v.inliers > 200
    # No loop edge, but one plane seen in both: the same place.
    assert v.same_place and v.T_a_b is None


@pytest.mark.parametrize("seed", [14, 15, 16])
def test_mono_dominant_plane_takes_the_homography_pose(seed: int) -> None:
    # ~80 % of the inliers on the wall: the essential matrix is unreliable, the homography's
    # decomposition is not, and the 60 points off the wall pick the physical solution.
    v = verify_mono(*_wall_pair(seed, 60), CAM.left, CFG)
    assert v.accepted and v.same_place, v.reason
    dt, dr = _pose_error(v.with_scale(float(np.linalg.norm(T_A_B[:3, 3]))).T_a_b, T_A_B)
    assert dt < 0.08 and dr < 0.3, (dt, dr)


# ---- records and config ---------------------------------------------------------------------
def test_verification_record_checks_itself() -> None:
    with pytest.raises(FabslamError, match="reason must be 'ok'"):
        Verification(0, 1, True, "fine", 50, 40, 0.5, np.eye(4), np.eye(6))
    with pytest.raises(FabslamError, match="needs T_a_b and information"):
        Verification(0, 1, True, "ok", 50, 40, 0.5)
    with pytest.raises(FabslamError, match="not positive definite"):
        Verification(0, 1, True, "ok", 50, 40, 0.5, np.eye(4), np.zeros((6, 6)))
    Verification(0, 1, False, "too few matches (3 < 30)", 3, 0, float("nan"))


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"ratio": 1.5}, "ratio"),
        ({"min_inliers": 3}, "min_inliers"),
        ({"ransac_px": 0.0}, "ransac_px"),
        ({"max_depth_m": float("nan")}, "max_depth_m"),
        ({"min_disparity_px": 0.0}, "min_disparity_px"),
        ({"min_spread": 2.0}, "min_spread"),
        ({"max_translation_m": -1.0}, "max_translation_m"),
        ({"ransac_confidence": 1.0}, "ransac_confidence"),
        ({"max_hamming": 300}, "max_hamming"),
    ],
)
def test_config_validation(kwargs: dict, message: str) -> None:
    with pytest.raises(ConfigError, match=message):
        VerifyConfig(**kwargs)


# ---- real frames ----------------------------------------------------------------------------
TUM_FR2 = PinholeCamera(520.9, 521.0, 325.1, 249.7, 640, 480)


def _orb_keyframe(path: str, kid: int) -> Keyframe:
    img = cv2.imread(path, cv2.IMREAD_GRAYSCALE)
    kps, des = cv2.ORB_create(1000).detectAndCompute(img, None)
    uv = np.array([k.pt for k in kps], dtype=np.float32)
    return _keyframe(kid, uv, des, None)


def test_real_tum_frames_same_and_different_place(shared_data) -> None:
    folder = need(shared_data / "places" / "tum_fr2_desk")
    kf = {i: _orb_keyframe(str(need(folder / f"{i}.png")), i) for i in (1, 3, 10)}
    same = verify_mono(kf[10], kf[1], TUM_FR2)
    other = verify_mono(kf[3], kf[1], TUM_FR2)
    assert same.accepted, same.reason
    assert same.inliers >= 50 and same.rmse_px < 1.0
    assert not other.accepted and "too few" in other.reason


def test_real_tum_planar_revisit_takes_the_homography_path(shared_data) -> None:
    """5-6 is the same place, but the desk plane dominates: a homography explains ~72 % of
    the essential-matrix inliers and the essential-matrix rotation varies by tens of degrees
    between RANSAC seeds. The homography path takes over; here the few points off the desk
    do not tell its two decompositions apart (7 vs 6), so it refuses to guess the pose, but
    the plane itself (>= 40 inliers, spread) shows the same place; 3-1 does not."""
    folder = need(shared_data / "places" / "tum_fr2_desk")
    kf = {i: _orb_keyframe(str(need(folder / f"{i}.png")), i) for i in (1, 3, 5, 6)}
    v = verify_mono(kf[6], kf[5], TUM_FR2)
    assert not v.accepted and v.reason.startswith("dominant plane")
    assert v.inliers >= 40
    assert v.same_place and v.T_a_b is None
    other = verify_mono(kf[3], kf[1], TUM_FR2)
    assert not other.same_place


def _kitti_keyframe(seq, i: int) -> Keyframe:
    """The keyframe the stereo VO makes of frame i (the first keyframe of a fresh VO)."""
    vo = StereoVO(seq.camera)
    vo.process(seq[i])
    return vo.result().keyframes[0]


def test_real_kitti_stereo_against_ground_truth(shared_data) -> None:
    seq = open_sequence(need(shared_data / "kitti" / "sequences" / "06"))
    kf = {i: _kitti_keyframe(seq, i) for i in (0, 2, 50)}
    v = verify_stereo(kf[2], kf[0], seq.camera)
    assert v.accepted, v.reason
    T_true = inverse(seq.ground_truth[0]) @ seq.ground_truth[2]
    dt, dr = _pose_error(v.T_a_b, T_true)
    # KITTI's relative ground truth and the project's own VO differ by ~0.15 deg per 1.2 m
    # in yaw on this clip; the verification agrees with the VO to ~0.05 deg.
    # The keyframes carry multi-scale ORB features besides the tracked corners (scale
    # invariance for revisits from farther away); their coarser positions cost accuracy:
    # 6.8 cm here against 3.1 cm with the tracked corners alone.
    assert dt < 0.08 and dr < 0.5, (dt, dr)
    assert v.T_a_b[2, 3] == pytest.approx(2.38, abs=0.08)  # drove 2.4 m forward
    far = verify_stereo(kf[50], kf[0], seq.camera)  # 60 m on, no overlap
    assert not far.accepted and "too few" in far.reason


def _mutual_ratio_matches(des_a: np.ndarray, des_b: np.ndarray, ratio: float = 0.8,
                          max_hamming: int = 64) -> np.ndarray:
    """The definition `match_binary` implements, searched in full: every b's nearest a."""
    bf = cv2.BFMatcher(cv2.NORM_HAMMING)
    back = {m.queryIdx: m.trainIdx for m in bf.match(des_b, des_a)}
    pairs = [(m.queryIdx, m.trainIdx) for m, n in (p for p in bf.knnMatch(des_a, des_b, k=2)
                                                   if len(p) == 2)
             if m.distance < ratio * n.distance and m.distance <= max_hamming
             and back.get(m.trainIdx) == m.queryIdx]
    return np.array(pairs, dtype=np.int64).reshape(-1, 2)


def test_match_binary_back_search_of_chosen_only_gives_the_full_mutual_matches() -> None:
    """The mutual check searches back only from the b that some a chose: the same pairs as a
    back search of every b, with ties (repeated descriptors) and unrelated ones mixed in."""
    from vo_frontend.features import match_binary

    rng = np.random.default_rng(7)
    for trial in range(20):
        na, nb = (int(n) for n in rng.integers(2, 800, 2))
        base = rng.integers(0, 256, (max(na, nb), 32), dtype=np.uint8)
        a = base[:na].copy()
        b = base[rng.permutation(max(na, nb))[:nb]]
        b = np.where(rng.random(b.shape) < 0.05, rng.integers(0, 256, b.shape, np.uint8), b)
        if trial % 3 == 0:
            b[: nb // 2] = b[0]  # many equal descriptors: ties in both directions
        got = match_binary(a, b)
        np.testing.assert_array_equal(got, _mutual_ratio_matches(a, b))
        assert trial % 3 == 0 or len(got) > 0
