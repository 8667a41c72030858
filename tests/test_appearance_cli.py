"""`fabslam vocab train` and `fabslam places`: outputs and bad input."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from fabslam.cli.main import main


def _texture(seed: int, shape: tuple[int, int] = (160, 200)) -> np.ndarray:
    rng = np.random.default_rng(seed)
    img = cv2.GaussianBlur(rng.random(shape), (0, 0), 2.5)
    img = cv2.normalize(img, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    for _ in range(12):
        x, y = (int(v) for v in rng.integers(0, shape[1], 1)), int(rng.integers(0, shape[0]))
        cv2.circle(img, (next(iter(x)), y), int(rng.integers(4, 14)), int(rng.integers(0, 255)), -1)
    return img


@pytest.fixture(scope="module")
def images(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    root = tmp_path_factory.mktemp("imgs")
    train, test = root / "train", root / "test"
    train.mkdir()
    test.mkdir()
    for k in range(8):
        cv2.imwrite(str(train / f"t{k}.png"), _texture(100 + k))
    # Test stream: four places, then the first two again (slightly shifted).
    for k in range(4):
        cv2.imwrite(str(test / f"{k:02d}.png"), _texture(k))
    for k in range(2):
        cv2.imwrite(str(test / f"{k + 4:02d}.png"), np.roll(_texture(k), 3, axis=1))
    return {"root": root, "train": train, "test": test}


@pytest.fixture(scope="module")
def vocab(images: dict[str, Path]) -> Path:
    out = images["root"] / "v.npz"
    assert main(["-q", "vocab", "train", str(images["train"]), "--out", str(out),
                 "--words", "400", "--features", "150"]) == 0
    return out


def test_vocab_train_writes_a_loadable_vocabulary(vocab: Path, capsys) -> None:
    from appearance.vocabulary import load_vocabulary

    v = load_vocabulary(vocab)
    assert v.n_words == 400 and v.n_training_images == 8 and v.training_gist.shape == (8, 512)


def test_places_writes_matches_and_precision_recall(
    images: dict[str, Path], vocab: Path, tmp_path: Path, capsys
) -> None:
    truth = tmp_path / "truth.csv"
    truth.write_text("4,0\n5,1\n")
    out, plot = tmp_path / "m.csv", tmp_path / "pr.png"
    capsys.readouterr()
    rc = main(["-q", "places", str(images["test"]), "--vocab", str(vocab), "--out", str(out),
               "--truth", str(truth), "--plot", str(plot), "--features", "150",
               "--likelihood-exponent", "1"])  # a 400-word vocabulary: little evidence
    assert rc == 0
    summary = json.loads(capsys.readouterr().out)
    rows = list(csv.DictReader(out.open()))
    assert [r["index"] for r in rows] == [str(k) for k in range(6)]
    assert rows[0]["match_index"] == "-1" and rows[0]["match_path"] == ""
    assert rows[4]["match_index"] == "0" and rows[5]["match_index"] == "1"
    assert all(r["match_index"] == "-1" for r in rows[1:4])
    assert float(rows[4]["probability"]) >= 0.9
    assert summary["images"] == 6 and summary["places"] == 4
    assert summary["closures"]["swept_recall_at_100_precision"] == 1.0
    assert summary["closures"]["recall_at_threshold"] == 1.0
    assert summary["closures"]["precision_at_threshold"] == 1.0
    assert plot.stat().st_size > 1000
    assert Path(summary["plots"][1]).name == "pr_matrix.png"
    assert Path(summary["plots"][1]).stat().st_size > 1000


def test_places_mean_field_normaliser_finds_the_same_revisits(
    images: dict[str, Path], vocab: Path, tmp_path: Path
) -> None:
    out = tmp_path / "m.csv"
    rc = main(["-q", "places", str(images["test"]), "--vocab", str(vocab), "--out", str(out),
               "--features", "150", "--likelihood-exponent", "1", "--new-place", "mean-field"])
    assert rc == 0
    rows = list(csv.DictReader(out.open()))
    assert [r["match_index"] for r in rows] == ["-1", "-1", "-1", "-1", "0", "1"]
    assert min(float(rows[k]["probability"]) for k in (4, 5)) >= 0.9


def test_places_without_vocab_trains_and_says_so(
    images: dict[str, Path], tmp_path: Path, capsys, caplog
) -> None:
    out = tmp_path / "m.csv"
    rc = main(["places", str(images["train"]), "--out", str(out), "--words", "40",
               "--features", "100"])
    assert rc == 0
    assert "no --vocab" in capsys.readouterr().err + caplog.text
    assert len(out.read_text().splitlines()) == 9


def test_places_without_vocab_is_calibrated_on_the_images_frame_order(
    images: dict[str, Path], tmp_path: Path, capsys
) -> None:
    """Regression (issue 10): without --vocab FAB-MAP ran on its uncalibrated defaults
    (exponent 0.05, p_detect 0.39) and accepted no match on real images."""
    from appearance.fabmap import FabMapConfig

    out = tmp_path / "m.csv"
    assert main(["-q", "places", str(images["test"]), "--out", str(out), "--words", "40",
                 "--features", "100"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["calibration"].startswith("the evaluated images' frame order")
    assert summary["likelihood_exponent"] != FabMapConfig().likelihood_exponent
    assert 0 < summary["p_false"] < summary["p_detect"] < 1


def test_vocab_train_default_size_follows_the_training_set(images: dict[str, Path],
                                                           tmp_path: Path) -> None:
    """Regression (issue 18): the CLI default was a fixed 5000 words, whatever the number
    of training descriptors; without --words the library's default size applies."""
    from appearance.vocabulary import MIN_DESCRIPTORS_PER_WORD, load_vocabulary

    out = tmp_path / "v.npz"
    assert main(["-q", "vocab", "train", str(images["train"]), "--out", str(out),
                 "--features", "150"]) == 0
    v = load_vocabulary(out)
    # 8 images x at most 150 descriptors, at least 10 descriptors per word
    assert 2 <= v.n_words <= 8 * 150 // MIN_DESCRIPTORS_PER_WORD


def _fails(argv: list[str], capsys, *needles: str) -> None:
    assert main(argv) == 1
    err = capsys.readouterr().err
    for n in needles:
        assert n in err, err


def test_bad_input(images: dict[str, Path], vocab: Path, tmp_path: Path, capsys) -> None:
    empty = tmp_path / "empty"
    empty.mkdir()
    (empty / "notes.txt").write_text("x")
    out = str(tmp_path / "m.csv")
    _fails(["-q", "places", str(empty), "--vocab", str(vocab), "--out", out], capsys,
           str(empty), "no images found", "1 other files")
    bad_img = tmp_path / "badimg"
    bad_img.mkdir()
    (bad_img / "a.png").write_bytes(b"not a png")
    _fails(["-q", "places", str(bad_img), "--vocab", str(vocab), "--out", out], capsys,
           str(bad_img / "a.png"), "cannot decode")
    _fails(["-q", "vocab", "train", str(tmp_path / "notes.txt"), "--out", out], capsys,
           "no such file")
    (tmp_path / "doc.txt").write_text("x")
    _fails(["-q", "vocab", "train", str(tmp_path / "doc.txt"), "--out", out], capsys,
           "doc.txt: not an image file")
    corrupt = tmp_path / "corrupt.npz"
    corrupt.write_bytes(vocab.read_bytes()[:500])
    _fails(["-q", "places", str(images["test"]), "--vocab", str(corrupt), "--out", out],
           capsys, str(corrupt))
    other = tmp_path / "other.npz"
    with np.load(vocab) as z:
        arrays = {k: z[k] for k in z.files}
    arrays["format_version"] = np.array(99)
    np.savez(other, **arrays)
    _fails(["-q", "places", str(images["test"]), "--vocab", str(other), "--out", out],
           capsys, str(other), "format version 99")
    wrong = tmp_path / "wrong.npy"
    np.save(wrong, np.zeros((5, 5)))
    _fails(["-q", "places", str(images["test"]), "--vocab", str(vocab), "--out", out,
            "--truth", str(wrong)], capsys, str(wrong), "(6, 6)")
    _fails(["-q", "places", str(images["test"]), "--vocab", str(vocab), "--out", out,
            "--plot", str(tmp_path / "p.png")], capsys, "needs --truth")
    assert not Path(out).exists()


def test_places_bad_sequences(images: dict[str, Path], vocab: Path, tmp_path: Path,
                              capsys) -> None:
    out = tmp_path / "m.csv"
    # A window as long as the sequence leaves no candidate: an error naming the window.
    _fails(["-q", "places", str(images["test"]), "--vocab", str(vocab), "--out", str(out),
            "--exclude", "5"], capsys, "exclusion window of 5", "6 images")
    # Images without any feature.
    blank = tmp_path / "blank"
    blank.mkdir()
    for k in range(3):
        cv2.imwrite(str(blank / f"{k}.png"), np.full((120, 160), 128, np.uint8))
    _fails(["-q", "places", str(blank), "--vocab", str(vocab), "--out", str(out)], capsys,
           str(blank), "no features in any of the 3 images")
    # A truth file of another size.
    pairs = tmp_path / "t.csv"
    pairs.write_text("9,0\n")
    _fails(["-q", "places", str(images["test"]), "--vocab", str(vocab), "--out", str(out),
            "--truth", str(pairs)], capsys, str(pairs), "out of range")
    # A single image: a stated empty result.
    one = tmp_path / "one"
    one.mkdir()
    cv2.imwrite(str(one / "a.png"), _texture(7))
    capsys.readouterr()
    assert main(["-q", "places", str(one), "--out", str(out)]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["matches"] == 0 and "single image" in summary["note"]
    assert len(out.read_text().splitlines()) == 2
    # Some images without features: stated, and they never match.
    mixed = tmp_path / "mixed"
    mixed.mkdir()
    for k, p in enumerate(sorted(images["test"].iterdir())):
        cv2.imwrite(str(mixed / f"{k:02d}.png"), cv2.imread(str(p), cv2.IMREAD_GRAYSCALE))
    cv2.imwrite(str(mixed / "03.png"), np.full((160, 200), 90, np.uint8))
    assert main(["-q", "places", str(mixed), "--vocab", str(vocab), "--out", str(out),
                 "--features", "150"]) == 0
    summary = json.loads(capsys.readouterr().out)
    assert summary["images_without_features"] == [str(mixed / "03.png")]


def test_places_verify_adds_columns_and_needs_intrinsics(
    images: dict[str, Path], vocab: Path, tmp_path: Path, capsys
) -> None:
    out = tmp_path / "m.csv"
    _fails(["-q", "places", str(images["test"]), "--vocab", str(vocab), "--out", str(out),
            "--verify"], capsys, "--calib")
    calib = tmp_path / "calib.yaml"
    calib.write_text("fx: 200\nfy: 200\ncx: 100\ncy: 80\n")
    capsys.readouterr()
    assert main(["-q", "places", str(images["test"]), "--vocab", str(vocab), "--out", str(out),
                 "--features", "150", "--likelihood-exponent", "1", "--verify",
                 "--calib", str(calib)]) == 0
    summary = json.loads(capsys.readouterr().out)
    rows = list(csv.DictReader(out.open()))
    assert list(rows[0]) == ["index", "path", "match_index", "match_path", "probability",
                             "verified", "inliers"]
    checked = [r for r in rows if r["verified"] != ""]
    # Each match FAB-MAP accepted was verified; the 3 px shifted copies of a random texture
    # are the same image up to a translation: a pure rotation or a plane, never a pose.
    assert checked and all(r["match_index"] != "-1" for r in checked)
    assert len(summary["verified"]) + len(summary["rejected_by_verification"]) == len(checked)
    assert all(r["verified"] in ("0", "1") and int(r["inliers"]) >= 0 for r in checked)
