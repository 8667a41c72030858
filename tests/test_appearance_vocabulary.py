"""Vocabulary: k-means, the coarse-to-fine index, quantisation, the file format."""

from __future__ import annotations

import threading
import zipfile
from pathlib import Path

import numpy as np
import pytest
from threadpoolctl import threadpool_info, threadpool_limits

from appearance.features import FeatureConfig, extract_descriptors, root_sift
from appearance.kmeans import allocate_words, kmeans
from appearance.vocabulary import (
    Vocabulary,
    VocabularyConfig,
    load_vocabulary,
    save_vocabulary,
    single_threaded_blas,
    train_vocabulary,
    train_words,
)
from fabslam.core.errors import ConfigError, VocabularyError


def _blobs(rng: np.random.Generator, k: int, n: int, d: int = 128, noise: float = 0.02):
    centres = rng.random((k, d)).astype(np.float32)
    labels = rng.integers(0, k, n)
    return centres, (centres[labels] + noise * rng.standard_normal((n, d))).astype(np.float32)


def test_kmeans_recovers_separated_blobs() -> None:
    rng = np.random.default_rng(0)
    centres, x = _blobs(rng, 8, 2000, d=16)
    found, labels, mse = kmeans(x, 8, rng)
    # Every true centre has a found centre within the noise level.
    d = np.linalg.norm(centres[:, None] - found[None], axis=2)
    assert d.min(axis=1).max() < 0.05
    assert mse == pytest.approx(16 * 0.02**2, rel=0.2)
    assert np.bincount(labels, minlength=8).min() > 0


def test_allocate_is_proportional_and_exact() -> None:
    a = allocate_words(np.array([100, 50, 1, 49]), 20)
    assert a.sum() == 20 and a[2] == 1 and a[0] > a[1] >= a[3]
    assert np.all(allocate_words(np.array([3, 3, 3]), 9) == 3)


def _vocab(rng: np.random.Generator, n_words: int = 400, n_images: int = 30) -> Vocabulary:
    _, x = _blobs(rng, 600, n_images * 100, noise=0.05)
    sets = np.split(x, n_images)
    return train_vocabulary(sets, VocabularyConfig(n_words=n_words), "rootsift", rng,
                            training_gist=rng.random((n_images, 8)))


def test_index_agrees_with_exact_search() -> None:
    rng = np.random.default_rng(1)
    v = _vocab(rng)
    assert v.n_words == 400 and v.n_cells == 20
    assert np.all(np.diff(v.cell_offsets) >= 1)
    # Queries from the training distribution: the training descriptors, perturbed.
    rng2 = np.random.default_rng(9)
    _, x = _blobs(np.random.default_rng(1), 600, 3000, noise=0.05)
    q = (x[rng2.choice(3000, 1000)] + 0.01 * rng2.standard_normal((1000, 128))).astype(np.float32)
    exact = v.quantise(q, exact=True)
    # Brute force reference for the exact search.
    ref = np.argmin(((q[:, None, :] - v.words[None]) ** 2).sum(-1), axis=1)
    assert np.mean(exact == ref) > 0.999
    assert v.agreement(q) > 0.9
    assert v.agreement(q, n_probe=v.n_cells) == 1.0
    assert v.stats["index_agreement"] > 0.9


def test_occurrence_and_observed_words() -> None:
    rng = np.random.default_rng(2)
    v = _vocab(rng)
    d = v.words[[3, 3, 17, 250]] + 1e-4
    assert v.observed_words(d).tolist() == [3, 17, 250]
    z = v.occurrence(d)
    assert z.dtype == bool and z.shape == (400,) and np.flatnonzero(z).tolist() == [3, 17, 250]
    assert v.quantise(np.zeros((0, 128), np.float32)).shape == (0,)
    with pytest.raises(VocabularyError, match=r"\(N, 128\)"):
        v.quantise(np.zeros((3, 64), np.float32))


def test_training_words_and_tree_are_stored() -> None:
    rng = np.random.default_rng(3)
    v = _vocab(rng)
    assert v.n_training_images == 30
    assert v.chow_liu is not None and v.chow_liu.n_words == 400
    occ = v.training_occurrence()
    assert occ.shape == (30, 400)
    assert np.array_equal(np.flatnonzero(occ[4].toarray()), v.training_words(4))


def test_save_load_roundtrip(tmp_path: Path) -> None:
    rng = np.random.default_rng(4)
    v = _vocab(rng)
    path = save_vocabulary(v, tmp_path / "v.npz")
    w = load_vocabulary(path)
    for name in ("words", "cell_centres", "cell_offsets", "training_indptr",
                 "training_indices", "training_gist"):
        assert np.array_equal(getattr(v, name), getattr(w, name))
    assert np.array_equal(v.chow_liu.parent, w.chow_liu.parent)
    assert np.array_equal(v.chow_liu.p_given_parent, w.chow_liu.p_given_parent)
    assert w.descriptor == "rootsift" and w.stats == v.stats
    _, q = _blobs(rng, 600, 300, noise=0.05)
    assert np.array_equal(v.quantise(q), w.quantise(q))


def _rewrite(src: Path, dst: Path, **changes: object) -> Path:
    with np.load(src) as z:
        arrays = {k: z[k] for k in z.files}
    arrays.update(changes)
    for k in [k for k, val in changes.items() if val is None]:
        del arrays[k]
    np.savez(dst, **arrays)
    return dst


def test_bad_files_raise_vocabulary_error(tmp_path: Path) -> None:
    rng = np.random.default_rng(5)
    good = save_vocabulary(_vocab(rng, n_words=50, n_images=6), tmp_path / "v.npz")
    with pytest.raises(VocabularyError, match="not found"):
        load_vocabulary(tmp_path / "missing.npz")
    junk = tmp_path / "junk.npz"
    junk.write_bytes(b"this is not a zip file")
    with pytest.raises(VocabularyError, match="junk.npz: cannot read"):
        load_vocabulary(junk)
    trunc = tmp_path / "trunc.npz"
    trunc.write_bytes(good.read_bytes()[: good.stat().st_size // 2])
    with pytest.raises(VocabularyError, match="trunc.npz"):
        load_vocabulary(trunc)
    old = _rewrite(good, tmp_path / "old.npz", format_version=np.array(0))
    with pytest.raises(VocabularyError, match="old.npz: vocabulary format version 0"):
        load_vocabulary(old)
    other = _rewrite(good, tmp_path / "other.npz", kind=np.array("something-else"))
    with pytest.raises(VocabularyError, match="other.npz: not a fabslam vocabulary"):
        load_vocabulary(other)
    shape = _rewrite(good, tmp_path / "shape.npz", cl_parent=np.array([-1, 0], np.int32))
    with pytest.raises(VocabularyError, match="shape.npz"):
        load_vocabulary(shape)
    missing = _rewrite(good, tmp_path / "missing_key.npz", words=None)
    with pytest.raises(VocabularyError, match="missing words"):
        load_vocabulary(missing)
    offsets = _rewrite(good, tmp_path / "offsets.npz", cell_offsets=np.array([0, 3]))
    with pytest.raises(VocabularyError, match="offsets.npz: cell offsets"):
        load_vocabulary(offsets)
    assert zipfile.is_zipfile(good)


def test_training_errors_and_config() -> None:
    rng = np.random.default_rng(6)
    x = rng.random((50, 128)).astype(np.float32)
    with pytest.raises(VocabularyError, match="cannot learn 100 words from 50"):
        train_words(x, VocabularyConfig(n_words=100), "sift", rng)
    with pytest.raises(VocabularyError, match="at least 2 images"):
        train_vocabulary([x], VocabularyConfig(n_words=10), "sift", rng)
    with pytest.raises(ConfigError, match="n_probe"):
        VocabularyConfig(n_probe=0)


def test_features_sift_and_rootsift() -> None:
    rng = np.random.default_rng(7)
    img = (rng.random((240, 320)) * 255).astype(np.uint8)
    import cv2

    img = cv2.GaussianBlur(img, (0, 0), 2.0)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX)
    d = extract_descriptors(img, FeatureConfig(kind="sift", max_features=200))
    r = extract_descriptors(img, FeatureConfig(kind="rootsift", max_features=200))
    assert d.shape[1] == 128 and 0 < d.shape[0] <= 200 and r.shape == d.shape
    np.testing.assert_allclose(np.linalg.norm(r, axis=1), 1.0, atol=1e-5)
    np.testing.assert_allclose(r, root_sift(d), atol=1e-6)
    assert extract_descriptors(np.zeros((64, 64), np.uint8)).shape == (0, 128)
    with pytest.raises(ConfigError, match="descriptor kind"):
        FeatureConfig(kind="orb")


def _blas_threads() -> list[int]:
    return [i["num_threads"] for i in threadpool_info() if i["user_api"] == "blas"]


def test_single_threaded_blas_sets_one_thread_and_restores() -> None:
    with threadpool_limits(limits=2, user_api="blas"):
        if not _blas_threads():
            pytest.skip("no BLAS library that threadpoolctl can control in this process")
        before = _blas_threads()
        with single_threaded_blas():
            assert _blas_threads() == [1] * len(before)
            with single_threaded_blas():  # nested: still one thread
                assert _blas_threads() == [1] * len(before)
            assert _blas_threads() == [1] * len(before)
        assert _blas_threads() == before


def test_single_threaded_blas_overlapping_threads_restore_the_original_count() -> None:
    """Blocks overlapping in two threads (A enters, B enters, A leaves, B leaves) leave the
    original count: with a per-block save/restore of OpenBLAS's process-wide count (a first
    threadpoolctl version of this function) they left the process at one thread, and
    threadpoolctl ignores a restore from a thread that did not set the limit."""
    if not _blas_threads():
        pytest.skip("no BLAS library that threadpoolctl can control in this process")
    before = _blas_threads()
    seen: list[list[int]] = []
    a_in = threading.Event()

    def user_a() -> None:
        with single_threaded_blas():
            a_in.set()
            seen.append(_blas_threads())

    def user_b() -> None:
        a_in.wait()
        with single_threaded_blas():
            seen.append(_blas_threads())

    threads = [threading.Thread(target=user_a), threading.Thread(target=user_b)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert seen == [[1] * len(before)] * 2
    assert _blas_threads() == before
