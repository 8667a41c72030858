"""What `fabslam demo` will make and where, before it starts: the demo's town and its
training town, the vocabulary's recipe, whether the cache holds them already (`plan_demo`),
and the one-line plan with the expected time that the demo prints first (`describe_plan`).
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

from appearance.features import FeatureConfig
from fabslam.app.pipeline import RunConfig
from sequences.synthetic.config import FORMAT_VERSION
from sequences.synthetic.generate import TownConfig, config_key

# The training town shares the generator (so the motifs that cause aliasing) but not the
# seed: other buildings, other routes.
TRAIN_SEED_OFFSET = 1000
TRAIN_FRAMES = 300
TRAIN_STRIDE = 3
VOCABULARY_WORDS = 5000


def demo_town(seed: int = 0, n_sessions: int = 2, n_frames: int = 600,
              width: int | None = None, height: int | None = None) -> TownConfig:
    """The town `fabslam demo` drives through: the generator's defaults without depth images
    (nothing in the demo reads them; their PNGs were a tenth of the render time), with image
    stacks (`TownConfig.frame_stacks`: the sessions read raw memory-mapped images instead of
    decoding PNGs, 3.5 s of a warm session's 31 s CPU), optionally smaller images (for quick
    checks; the default size is the one the figures are quoted at).
    """
    base = TownConfig(seed=seed, n_sessions=n_sessions, n_frames=n_frames, write_depth=False,
                      frame_stacks=True)
    return replace(base, width=base.width if width is None else width,
                   height=base.height if height is None else height)


def training_town(config: TownConfig) -> TownConfig:
    """The training town of a demo town: another seed, one session, no depth images."""
    return TownConfig(seed=config.seed + TRAIN_SEED_OFFSET, n_sessions=1, n_frames=TRAIN_FRAMES,
                      width=config.width, height=config.height, write_depth=False)


def training_frames(train: TownConfig) -> list[int]:
    """The training-town frames the vocabulary learns from: every TRAIN_STRIDE-th one."""
    return list(range(0, train.n_frames, TRAIN_STRIDE))


def vocabulary_recipe(train: TownConfig, features: FeatureConfig, seed: int) -> dict:
    """Everything the demo vocabulary depends on (kept beside it as .json)."""
    return {"train": {"format_version": FORMAT_VERSION, "config": train.to_dict()},
            "features": asdict(features), "words": VOCABULARY_WORDS,
            "stride": TRAIN_STRIDE, "seed": seed}


def recipe_matches(path: Path, recipe: dict) -> bool:
    try:
        return path.is_file() and json.loads(path.with_suffix(".json").read_text()) == recipe
    except (OSError, ValueError):
        return False


@dataclass(frozen=True)
class DemoPlan:
    """Where the demo's town and vocabulary live and whether they must be made.

    Attributes:
        town_dir: the town folder (a cache folder named by `config_key`, or DATA/town).
        vocab_path: the vocabulary file (its recipe sits beside it as .json).
        render_town: the town folder does not hold this config yet.
        train_vocabulary: the vocabulary file does not hold this recipe yet.
    """

    town_dir: Path
    vocab_path: Path
    render_town: bool
    train_vocabulary: bool


def plan_demo(data_dir: Path, town: TownConfig, config: RunConfig,
              cache_dir: Path | None) -> DemoPlan:
    """Where the town and the vocabulary of a demo live, and which of them exist already.

    With a `cache_dir` both live there, named by the hash of what determines them, so every
    demo of the same config (any --data) reuses them; without one, under `data_dir`.
    """
    train = training_town(town)
    if cache_dir is not None:
        town_dir = cache_dir / "towns" / config_key(town)
        vocab_path = (cache_dir / "vocabularies"
                      / f"{config_key(train)}-{VOCABULARY_WORDS}-{config.seed}.npz")
    else:
        town_dir, vocab_path = data_dir / "town", data_dir / "vocab.npz"
    meta = town_dir / "synth.json"
    render = True
    try:
        data = json.loads(meta.read_text())
        render = not (data.get("format_version") == FORMAT_VERSION
                      and data.get("config") == town.to_dict())
    except (OSError, ValueError):
        pass
    recipe = vocabulary_recipe(train, config.loops.features, config.seed)
    return DemoPlan(town_dir, vocab_path, render, not recipe_matches(vocab_path, recipe))


# Wall time of each step on an idle 2-core machine (s), for the plan line the demo prints
# first: the CPU time per step of a cold 2 x 600-frame demo on this project's 2-core machine
# (report.json "cpu_s", 2026-12-15, load 5-20: render 78.5 s, vocabulary 17.0 s, runs 67.7 s,
# map 9.7 s), divided by the cores each step keeps busy (render and runs 2, vocabulary about
# 1.5, map 1) and, where it scales so, by the 1200 frames. The render is 5 % cheaper since
# (render_stereo A/B in one process: 42.5 vs 44.8 ms CPU a frame), and a vocabulary made
# beside the town (`_town_and_vocabulary`) adds its 17 s of CPU over both cores. Issue 18
# took 7 % off the map step's CPU (the join, map write and export: 9.31 -> 8.66 s, base and
# new code side by side in one run at load 25-35; the session runs unchanged, 1.004x).
# demo19 scaled the runs and the map step by their CPU against main's in the same period
# (warm demos side by side, load 28-45, report.json "cpu_s": runs 71.6 vs 80.5 s, 0.889x:
# image stacks instead of PNG decoding, no scipy.stats import; map 8.3 vs 11.5 s, 0.718x:
# the sessions' map files are compressed where the sessions ran): 0.028 -> 0.025 and
# 0.0075 -> 0.0054.
RENDER_S_PER_FRAME = 0.031
VOCAB_S = 11.0
VOCAB_BESIDE_TOWN_S = 8.5
RUN_S_PER_FRAME = 0.025
MAP_S_PER_FRAME = 0.0054


def expected_seconds(plan: DemoPlan, town: TownConfig) -> float:
    """A rough wall time of the demo on an idle 2-core machine (s), scaled by image size."""
    frames = town.n_sessions * town.n_frames
    pixels = town.width * town.height / (960 * 288)
    s = frames * (RUN_S_PER_FRAME * pixels + MAP_S_PER_FRAME)
    if plan.render_town:
        s += frames * RENDER_S_PER_FRAME * pixels
    if plan.train_vocabulary:
        s += (VOCAB_BESIDE_TOWN_S if plan.render_town else VOCAB_S) * pixels
    return s


def describe_plan(plan: DemoPlan, town: TownConfig) -> str:
    """The one line the demo prints before it starts: what it will do and how long it takes."""
    steps = []
    steps.append(f"render the town ({town.n_sessions} x {town.n_frames} stereo frames)"
                 if plan.render_town else "reuse the town")
    steps.append(("train the vocabulary beside it" if plan.render_town else
                  "train the vocabulary") if plan.train_vocabulary else "reuse the vocabulary")
    steps.append(f"run {town.n_sessions} sessions, build and evaluate the map")
    return (f"demo: {', '.join(steps)}; about {expected_seconds(plan, town):.0f} s on an idle "
            f"2-core machine (town in {plan.town_dir})")


__all__ = [
    "DemoPlan",
    "MAP_S_PER_FRAME",
    "RENDER_S_PER_FRAME",
    "RUN_S_PER_FRAME",
    "TRAIN_FRAMES",
    "TRAIN_SEED_OFFSET",
    "TRAIN_STRIDE",
    "VOCABULARY_WORDS",
    "VOCAB_BESIDE_TOWN_S",
    "VOCAB_S",
    "demo_town",
    "describe_plan",
    "expected_seconds",
    "plan_demo",
    "recipe_matches",
    "training_frames",
    "training_town",
    "vocabulary_recipe",
]
