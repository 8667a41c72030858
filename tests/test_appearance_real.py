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

from appearance.fabmap import (
    FabMapConfig,
    fabmap_from_vocabulary,
    founding_observations,
    run_places,
)
from appearance.features import FeatureConfig, extract_descriptors
from appearance.vocabulary import VocabularyConfig, train_vocabulary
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
