"""Real images: TUM fr2/desk frames 1..10 with a vocabulary trained on KITTI (other images).

Target (issue 4): frame 10 matches frame 1 and frame 6 matches frame 5 with posterior >= 0.9,
and no other frame matches any earlier frame with posterior > 0.5. Not reached: with street
images (KITTI, or the synthetic town) as the only training set, words that are common in desk
scenes but rare in streets make every desk view resemble every other, and the sampled
new-place term cannot know that. With the tempered default likelihood the best earlier frame
is right for 10 and 6 (posteriors 0.55 and 0.79), but 2 -> 1 gets 0.92 and 3 -> 1 0.89; the
untempered model gives p = 1.0 to 2 -> 1, 3 -> 1, 5 -> 4, 7 -> 6, 9 -> 8 as well. Kept as a
strict xfail so that reaching the target shows up.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from appearance.fabmap import FabMapConfig, fabmap_from_vocabulary, run_places
from appearance.features import FeatureConfig, extract_descriptors
from appearance.vocabulary import VocabularyConfig, train_vocabulary
from tests.conftest import need
from vo_frontend.datasets.base import list_images, load_gray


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
    first: dict[int, int] = {}
    best = []
    for k, m in enumerate(matches):
        first.setdefault(m.place, k)
        best.append((first[m.candidate] + 1 if m.candidate >= 0 else -1,
                     m.candidate_probability))
    assert best[9][0] == 1 and best[9][1] >= 0.9
    assert best[5][0] == 5 and best[5][1] >= 0.9
    assert all(p <= 0.5 for k, (_, p) in enumerate(best) if k not in (5, 9))
