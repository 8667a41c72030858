"""Calibration on training sequences, recognition by image, and FAB-MAP's new options."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
import scipy.sparse as sp

from appearance.calibration import (
    Calibration,
    calibrate,
    consecutive_pairs,
    learn_detector_model,
    repeat_gap,
)
from appearance.chow_liu import learn_chow_liu
from appearance.fabmap import FabMap, FabMapConfig, calibrated, fabmap_from_vocabulary
from appearance.recognition import recognise, with_leave_out_samples
from appearance.vocabulary import VocabularyConfig, train_vocabulary
from fabslam.core.errors import ConfigError, VocabularyError


def _route(rng: np.random.Generator, n: int, v: int, pd: float, pf: float,
           drift: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """A drive past scene elements: element q exists for a stretch of frames; a frame
    detects an existing element with pd and a missing one with pf. Returns the (n, v)
    occurrence and the per-word frequency."""
    start = rng.integers(-drift, n, v)
    length = rng.integers(1, 3 * drift, v)
    t = np.arange(n)[:, None]
    exists = (t >= start) & (t < start + length)
    z = np.where(exists, rng.random((n, v)) < pd, rng.random((n, v)) < pf)
    return z, z.mean(axis=0)


def test_consecutive_pairs_stay_within_sequences() -> None:
    p = consecutive_pairs([3, 1, 2])
    np.testing.assert_array_equal(p, [[0, 1], [1, 2], [4, 5]])
    np.testing.assert_array_equal(consecutive_pairs([4], 2), [[0, 2], [1, 3]])


def test_detector_model_is_recovered_from_repeat_rates() -> None:
    rng = np.random.default_rng(0)
    z, pz = _route(rng, 400, 3000, pd=0.6, pf=0.01, drift=40)
    pd, pf = learn_detector_model(sp.csr_matrix(z), consecutive_pairs([400]), pz)
    assert pd == pytest.approx(0.6, abs=0.05)
    assert pf == pytest.approx(0.01, rel=0.35)
    with pytest.raises(VocabularyError, match="consecutive"):
        learn_detector_model(sp.csr_matrix(z), np.zeros((0, 2)), pz)


def test_repeat_gap_and_calibration_on_a_route() -> None:
    rng = np.random.default_rng(1)
    z, _ = _route(rng, 120, 400, pd=0.6, pf=0.01, drift=4)
    occ = sp.csr_matrix(z)
    gap = repeat_gap(occ, [120])
    assert 3 <= gap <= 30
    tree = learn_chow_liu(z)
    cal = calibrate(tree, occ, [120])
    assert isinstance(cal, Calibration)
    assert 0.4 < cal.p_detect < 0.8 and 0.001 < cal.p_false < 0.05
    assert 0.005 <= cal.likelihood_exponent <= 1.0 and cal.queries > 30
    assert cal.as_dict()["gap"] == cal.gap
    with pytest.raises(VocabularyError, match="add up"):
        calibrate(tree, occ, [100])
    with pytest.raises(VocabularyError, match="3 frames"):
        calibrate(tree, occ, [2] * 60)


def _vocab(rng: np.random.Generator, n_images: int, lengths: list[int] | None):
    centres = rng.normal(size=(60, 128)).astype(np.float32)
    descs = []
    for k in range(n_images):
        # Consecutive images share most of their "scene" (a sliding window over centres).
        base = centres[(np.arange(25) + 2 * k) % 60]
        descs.append(base + 0.05 * rng.normal(size=base.shape).astype(np.float32))
    vocab = train_vocabulary(descs, VocabularyConfig(n_words=60, n_probe=8), "sift",
                             np.random.default_rng(0), sequence_lengths=lengths)
    return vocab, descs


def test_train_vocabulary_stores_a_calibration_only_for_sequences() -> None:
    rng = np.random.default_rng(2)
    vocab, _ = _vocab(rng, 20, [20])
    cal = vocab.stats["calibration"]
    cfg = calibrated(FabMapConfig(), vocab)
    assert cfg.p_detect == cal["p_detect"] and cfg.likelihood_exponent == cal[
        "likelihood_exponent"]
    assert calibrated(FabMapConfig(calibration="fixed"), vocab) == FabMapConfig(
        calibration="fixed")
    plain, _ = _vocab(rng, 20, None)
    assert "calibration" not in plain.stats
    assert calibrated(FabMapConfig(), plain) == FabMapConfig()


def test_recognise_names_places_by_image_and_leave_out_samples() -> None:
    rng = np.random.default_rng(3)
    vocab, descs = _vocab(rng, 12, None)
    words = [vocab.training_words(i) for i in range(12)]
    loo = with_leave_out_samples(vocab, 12)
    with pytest.raises(VocabularyError, match="12 training images, 5"):
        with_leave_out_samples(vocab, 5)
    cfg = FabMapConfig(likelihood_exponent=0.5, ignore_recent=1)
    rec = recognise(fabmap_from_vocabulary(loo, cfg, np.random.default_rng(0)), words)
    assert rec.posteriors.shape == (12, 12)
    assert np.all(rec.posteriors.sum(axis=1) <= 1 + 1e-9)
    founders = [k for k, m in enumerate(rec.matches) if m.founded]
    # Columns of images that founded no place stay empty.
    others = sorted(set(range(12)) - set(founders))
    assert np.all(rec.posteriors[:, others] == 0)
    for k, m in enumerate(rec.matches):
        if m.match >= 0:
            assert rec.match_image[k] == founders[m.match]
    # Every sample of a 12-image vocabulary sits near observation 0 when the window is huge.
    wide = FabMap(vocab.chow_liu, words, replace(cfg, ignore_recent=20), np.random.default_rng(0),
                  sample_frames=np.arange(12))
    with pytest.raises(ConfigError, match="exclusion window"):
        wide.posterior(words[0])
    with pytest.raises(ConfigError, match="sample_frames"):
        FabMap(vocab.chow_liu, words, cfg, np.random.default_rng(0), sample_frames=np.arange(3))


def test_verify_callback_turns_a_match_into_a_new_place() -> None:
    rng = np.random.default_rng(4)
    vocab, _ = _vocab(rng, 10, None)
    words = [vocab.training_words(i) for i in range(10)]
    cfg = FabMapConfig(likelihood_exponent=1.0, match_threshold=0.5, calibration="fixed")
    stream = words[:5] + words[:5]
    plain = recognise(fabmap_from_vocabulary(vocab, cfg, np.random.default_rng(0)), stream)
    asked: list[tuple[int, int]] = []

    def refuse(q: int, m: int) -> bool:
        asked.append((q, m))
        return False

    refused = recognise(fabmap_from_vocabulary(vocab, cfg, np.random.default_rng(0)), stream,
                        verify=refuse)
    assert np.sum(plain.match_image >= 0) > 0
    assert np.all(refused.match_image == -1) and refused.n_places == 10
    assert asked and all(q > m for q, m in asked)
    assert sum(m.rejected for m in refused.matches) == len(asked)


def test_new_config_options_are_validated() -> None:
    for kw, msg in (({"calibration": "x"}, "calibration"), ({"motion_model": "x"}, "motion"),
                    ({"decision": "x"}, "decision"), ({"sequence_length": 0}, "sequence")):
        with pytest.raises(ConfigError, match=msg):
            FabMapConfig(**kw)


def test_calibration_with_a_known_revisit_does_not_count_it_as_new() -> None:
    """A route that returns to its start (as indoor_train's office_d435 does): frames 100-119
    re-observe the scene elements of frames 0-19. Without labels the calibration asks those
    queries "new place?" while the map holds their revisit, which penalises confidence;
    with the revisit known (`same_place`) kappa is larger (measured: 0.08 -> 1.0 here, and on
    office_d435 0.0885 -> 0.106) and the detector model, from consecutive pairs only, stays."""
    rng = np.random.default_rng(5)
    z, _ = _route(rng, 100, 400, pd=0.6, pf=0.01, drift=4)
    # The return sees 90 % of what the start saw, plus the detector's false positives.
    back = (z[:20] & (rng.random((20, 400)) < 0.9)) | (rng.random((20, 400)) < 0.01)
    z = np.vstack([z, back])
    occ = sp.csr_matrix(z)
    tree = learn_chow_liu(z)
    plain = calibrate(tree, occ, [120])
    revisit = np.array([(100 + k, j) for k in range(20) for j in range(max(k - 2, 0), k + 3)])
    known = calibrate(tree, occ, [120], same_place=revisit)
    assert known.gap == plain.gap and known.p_detect == plain.p_detect
    assert known.likelihood_exponent >= 2 * plain.likelihood_exponent
    assert known.log_loss < 0.8 * plain.log_loss
    # An empty list is no labels at all.
    assert calibrate(tree, occ, [120], same_place=np.zeros((0, 2))) == plain
    with pytest.raises(VocabularyError, match=r"same_place indices must lie in \[0, 120\)"):
        calibrate(tree, occ, [120], same_place=np.array([[0, 120]]))
