"""Real images: TUM fr2/desk frames 1..10 with a vocabulary trained on KITTI (other images).

Target (issue 4): frame 10 matches frame 1 and frame 6 matches frame 5 with posterior >= 0.9,
and no other frame matches any earlier frame with posterior > 0.5. Not reached, and held as a
strict xfail so that reaching it shows up. Every frame looks at the same desk, so neighbouring
views share most objects, and the true pairs stand out from the closest false pair by little
(benchmarks/fabmap.py, "separation"): 187 shared words for 6-5 against 169 for 4-3 (10k
words), 143 SIFT ratio-test matches against 111 for 3-2, 92 fundamental-matrix inliers
against 59. Whether "a new place" explains such overlap is the new-place term's call, and
its samples come from street images here: with the default (sampled, tempered) model 2 -> 1
gets p = 0.92; untempered every frame matches frame 1 at p ~ 1; the untempered mean-field
normaliser gets 10 -> 1 right at p = 1.0 but sends 6 to a new place (5 ranks first, p ~ 0).
Indoor training images (ViSP's lab sequences, Debian package visp-images-data) did not
help: every frame then matches frame 1 at p = 1.0.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from appearance.bow_baseline import bow_scores, idf_weights, sequence_filter
from appearance.evaluation import best_earlier, evaluate_closures, load_truth
from appearance.fabmap import (
    FabMapConfig,
    fabmap_from_vocabulary,
    founding_observations,
    run_places,
)
from appearance.features import FeatureConfig, extract_descriptors
from appearance.recognition import recognise
from appearance.vocabulary import VocabularyConfig, train_vocabulary
from fabslam.app.places import PairVerifier
from sequences.base import list_images, load_gray
from tests.conftest import need


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="street-trained new-place term too low for desk scenes: 2->1 at p=0.92 (see docstring)",
)
def test_tum_desk_revisits(shared_data: Path) -> None:
    tum = need(shared_data / "places" / "tum_fr2_desk")
    kitti = need(shared_data / "kitti" / "sequences" / "06" / "image_0")
    fcfg = FeatureConfig(max_features=1000)
    train = [extract_descriptors(load_gray(p), fcfg) for p in list_images(kitti)[::2]]
    vocab = train_vocabulary(train, VocabularyConfig(n_words=5000), "rootsift",
                             np.random.default_rng(0))
    words = [vocab.observed_words(extract_descriptors(load_gray(tum / f"{k}.png"), fcfg))
             for k in range(1, 11)]
    fm = fabmap_from_vocabulary(vocab, FabMapConfig(), np.random.default_rng(0))
    matches = run_places(fm, words)
    _, cand = founding_observations(matches)
    best = [(int(c) + 1 if c >= 0 else -1, m.candidate_probability)
            for c, m in zip(cand, matches, strict=True)]
    assert best[9][0] == 1 and best[9][1] >= 0.9
    assert best[5][0] == 5 and best[5][1] >= 0.9
    assert all(p <= 0.5 for k, (_, p) in enumerate(best) if k not in (5, 9))


@pytest.fixture(scope="module")
def indoor(shared_data: Path):
    """A 5000-word vocabulary trained (and calibrated) on places/indoor_train only, and the
    rtabmap_corridor frames described with the same features."""
    train_dirs = [need(shared_data / "places" / "indoor_train" / d)
                  for d in ("office_d435", "tum_fr3_office")]
    rtab = need(shared_data / "places" / "rtabmap_corridor")
    fcfg = FeatureConfig(min_side=640)
    paths = [list_images(d) for d in train_dirs]
    train = [extract_descriptors(load_gray(p), fcfg) for ps in paths for p in ps]
    vocab = train_vocabulary(train, VocabularyConfig(n_words=5000), "rootsift",
                             np.random.default_rng(0), sequence_lengths=[len(p) for p in paths])
    descs = [extract_descriptors(load_gray(p), fcfg) for p in list_images(rtab)]
    return vocab, descs, load_truth(rtab / "truth.npy", len(descs))


@pytest.mark.slow
def test_rtabmap_corridor_fabmap_beside_the_baseline(indoor) -> None:
    """The issue's protocol (previous 10 frames excluded). Measured: FAB-MAP accepts 40 of
    the 44 revisits at its default threshold, all correct (0.909; the target 0.95 is not
    reached: 58 and 60 have the right place at p = 0.82-0.85, 59 and 79 a wrong one; 45, a
    blurred frame without features, carries 44's match forward at 0.995: before, one motion
    step without evidence left it at 0.386), best earlier place right for 42; the baseline reaches
    0.89 swept (1.00 with its 10-frame filter). Nothing here was chosen on these frames: the
    calibration comes from indoor_train (p_detect 0.65, p_false 0.0103, exponent 0.0885)."""
    vocab, descs, truth = indoor
    cal = vocab.stats["calibration"]
    assert cal["p_detect"] == pytest.approx(0.65, abs=0.02)
    assert cal["likelihood_exponent"] == pytest.approx(0.0885, rel=0.2)
    rec = recognise(fabmap_from_vocabulary(vocab, FabMapConfig(ignore_recent=10),
                                           np.random.default_rng(0)),
                    [vocab.observed_words(d) for d in descs])
    fab = evaluate_closures(rec.candidate_image, rec.candidate_probability, truth, 10, 0.9)
    assert fab.precision_at_threshold == 1.0
    assert fab.recall_at_threshold >= 0.9
    # File 046 (image 45) has no feature: it keeps image 44's match (a place of images 2-6).
    assert len(descs[45]) == 0 and 2 <= rec.match_image[45] <= 6
    assert int(fab.correct.sum()) >= 42
    s = bow_scores([vocab.quantise(d) for d in descs], idf_weights(vocab.training_occurrence()))
    base = evaluate_closures(*best_earlier(s, 10), truth, 10)
    assert base.swept.recall_at_100 >= 0.8
    filt = evaluate_closures(*best_earlier(sequence_filter(s, 10), 10), truth, 10)
    assert filt.swept.recall_at_100 >= 0.95


@pytest.mark.slow
def test_rtabmap_corridor_route_filter(indoor) -> None:
    """FAB-MAP's sequence filter along the route in observation time (issue 10). At the length
    the towns select (2, `benchmarks/fabmap_real.FILTER_LENGTH`; the corridor chose nothing)
    measured 40 of 44 at the threshold with one wrong (59 -> 16 at p 0.909); at the baseline's
    own length (10, not selected) all 44, as the baseline's 10-frame filter. Before, the filter
    ran over place indices and divided by L whatever it knew: 0.84 at L = 10, 0.86 at 3."""
    vocab, descs, truth = indoor
    words = [vocab.observed_words(d) for d in descs]
    rep = {}
    for length in (2, 10):
        rec = recognise(fabmap_from_vocabulary(
            vocab, FabMapConfig(ignore_recent=10, sequence_length=length),
            np.random.default_rng(0)), words)
        rep[length] = evaluate_closures(rec.candidate_image, rec.candidate_probability, truth,
                                        10, 0.9)
    assert rep[2].recall_at_threshold >= 0.9 and rep[2].precision_at_threshold >= 0.97
    assert rep[10].recall_at_threshold == 1.0 and rep[10].precision_at_threshold == 1.0


@pytest.mark.slow
def test_tum_desk_places_verify_accepts_exactly_the_two_revisits(indoor, shared_data: Path) -> None:
    """`fabslam places tum_fr2_desk --verify` with the indoor_train vocabulary: FAB-MAP's
    accepted matches, each verified with calib.yaml; exactly 10-1 and 6-5 are verified as
    the same place. 6-5 is a desk plane whose pose is two-fold ambiguous: same place, no
    loop edge (`Verification.same_place`)."""
    vocab, _, _ = indoor
    tum = need(shared_data / "places" / "tum_fr2_desk")
    paths = [tum / f"{k}.png" for k in range(1, 11)]
    fcfg = FeatureConfig(min_side=640)
    words = [vocab.observed_words(extract_descriptors(load_gray(p), fcfg)) for p in paths]
    verifier = PairVerifier(paths, tum / "calib.yaml")
    recognise(fabmap_from_vocabulary(vocab, FabMapConfig(), np.random.default_rng(0)), words,
              verify=verifier)
    verified = {(c.query + 1, c.match + 1) for c in verifier.checks if c.verified}
    assert verified == {(10, 1), (6, 5)}
    plane = next(c for c in verifier.checks if (c.query, c.match) == (5, 4))
    assert plane.reason.startswith("same place, no unique pose: dominant plane")
