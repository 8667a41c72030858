"""Image stacks (`sequences.stacks`): the town writes them beside its PNGs when asked, a
sequence read through them gives exactly the PNGs' frames, and a stack that does not hold the
sequence's images is refused with the file named."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from fabslam.core.errors import DatasetError
from sequences import open_sequence
from sequences.stacks import create_stack, open_with_stacks, stack_path, with_stacks
from sequences.synthetic.config import TownConfig
from sequences.synthetic.generate import config_key, generate_town

TINY = TownConfig(blocks=3, texture_px_per_m=5.0, n_sessions=2, n_frames=6, width=160,
                  height=48, write_depth=False, frame_stacks=True)


@pytest.fixture(scope="module")
def town(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return generate_town(tmp_path_factory.mktemp("stacks") / "town", TINY, workers=2)


def test_stacks_give_the_png_frames(town: Path) -> None:
    for name in ("00", "01"):
        seq_dir = town / "sequences" / name
        assert stack_path(seq_dir, "image_0").is_file()
        plain, stacked = open_sequence(seq_dir), open_with_stacks(seq_dir)
        assert plain.left_stack is None and stacked.left_stack is not None
        assert stacked.right_stack is not None and stacked.left_stack.shape == (6, 48, 160)
        assert (stacked.left_paths, stacked.right_paths) == (plain.left_paths, plain.right_paths)
        for a, b in zip(plain, stacked, strict=True):
            assert np.array_equal(a.left, b.left) and np.array_equal(a.right, b.right)
            assert b.left.flags.writeable and b.left.flags.owndata  # a copy, not the map
        head = stacked.head(3)
        assert head.left_stack is not None and len(head.left_stack) == 3
        assert np.array_equal(head[2].right, plain[2].right)


def test_the_option_changes_nothing_else(tmp_path: Path, town: Path) -> None:
    plain = generate_town(tmp_path / "plain", replace(TINY, frame_stacks=False))
    assert not stack_path(plain / "sequences" / "00", "image_0").exists()
    assert "frame_stacks" not in replace(TINY, frame_stacks=False).to_dict()
    assert config_key(TINY) != config_key(replace(TINY, frame_stacks=False))
    for sub in ("image_0", "image_1"):
        for a in sorted((plain / "sequences" / "00" / sub).iterdir()):
            assert a.read_bytes() == (town / "sequences" / "00" / sub / a.name).read_bytes()


def test_a_sequence_without_stacks_is_unchanged(tmp_path: Path, town: Path) -> None:
    seq = open_sequence(town / "sequences" / "00")
    bare = replace(seq, root=tmp_path)  # no stacks beside these "folders"
    assert with_stacks(bare) is bare


def _copy_sequence(town: Path, dst: Path) -> Path:
    src = town / "sequences" / "00"
    for f in src.rglob("*"):
        if f.is_file():
            (dst / f.relative_to(src)).parent.mkdir(parents=True, exist_ok=True)
            (dst / f.relative_to(src)).write_bytes(f.read_bytes())
    return dst


def test_a_stale_stack_is_refused_naming_the_file(tmp_path: Path, town: Path) -> None:
    seq_dir = _copy_sequence(town, tmp_path / "00")
    path = stack_path(seq_dir, "image_1")
    stack = np.load(path, mmap_mode="r+")
    stack[-1] = 255 - stack[-1]
    stack.flush()
    del stack
    with pytest.raises(DatasetError, match=r"image_1\.npy: image 5 differs from .*000005\.png"):
        open_with_stacks(seq_dir)


@pytest.mark.parametrize("shape", [(5, 48, 160), (6, 48, 161)])
def test_a_stack_of_the_wrong_shape_is_refused(tmp_path: Path, town: Path,
                                               shape: tuple[int, int, int]) -> None:
    seq_dir = _copy_sequence(town, tmp_path / "00")
    path = stack_path(seq_dir, "image_0")
    path.unlink()
    create_stack(path, *shape).flush()
    with pytest.raises(DatasetError, match=r"image_0\.npy|image stack"):
        open_with_stacks(seq_dir)


def test_a_stack_that_is_no_npy_is_refused(tmp_path: Path, town: Path) -> None:
    seq_dir = _copy_sequence(town, tmp_path / "00")
    stack_path(seq_dir, "image_0").write_bytes(b"not a stack")
    with pytest.raises(DatasetError, match=r"image_0\.npy: not a readable image stack"):
        open_with_stacks(seq_dir)
