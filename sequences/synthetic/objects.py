"""Objects to detect in the synthetic town (opt-in: `TownConfig.objects_per_class`), and the
noisy per-frame score maps of a simulated object detector for them.

The objects are small boxes standing on the sidewalks of the driven streets, between the
building line and the lamp posts, one distinctive texture per class. Their true positions
(footprint centre, half height) go into synth.json; the generator writes, per session and
frame, a score image with one channel per class (`scores/NN/%06d.png`, RGB = classes 0-2,
score = value / 255, plus `scores/NN/classes.txt`, the layout `backend.dense.scores` reads),
and `objects/NN_visible.csv` (frame, object, visible pixels in cam0).

The simulated detector: the true object mask of its class, blurred (the response of a sliding
window is blobby) and scaled by a per-view confidence, missed in some views, a weak response
to objects of the other classes, false blobs at random places, and pixel noise.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

# (name, footprint side m, height m): a thin post, a bin and a kiosk-sized cabinet, sizes of
# real street furniture; all smaller than the town's advertising columns (1.3 m, 3.2 m).
OBJECT_CLASSES: tuple[tuple[str, float, float], ...] = (
    ("bollard", 0.3, 1.0),
    ("bin", 0.7, 1.1),
    ("cabinet", 1.0, 1.6),
)
# Distance of the object centres from the block edge (m): the sidewalk is 3 m wide with the
# lamp posts at 2.4 m and the columns' faces from 1.75 m, so objects up to 1 m wide fit.
OBJECT_OFFSET_M = 1.2
MIN_SPACING_M = 5.0

# Simulated detector (rates typical of a sliding-window detector's dense response maps)
BLUR_PX = 2.0
P_MISS = 0.15
CONFIDENCE = (0.55, 1.0)
CROSS_RESPONSE = 0.25
FALSE_BLOBS_PER_FRAME = 1.5
FALSE_SIGMA_PX = (3.0, 10.0)
FALSE_AMPLITUDE = (0.3, 0.9)
NOISE_SIGMA = 0.05


@dataclass(frozen=True)
class TownObject:
    """One object of the town.

    Attributes:
        index: object number.
        cls: class index into OBJECT_CLASSES.
        centre: (3,) footprint centre at half height (town frame, m).
        size: footprint side (m); height: m.
    """

    index: int
    cls: int
    centre: tuple[float, float, float]
    size: float
    height: float

    def to_json(self) -> dict:
        return {"index": self.index, "class": OBJECT_CLASSES[self.cls][0], "class_index": self.cls,
                "position": [round(v, 6) for v in self.centre], "size_m": self.size,
                "height_m": self.height}


def object_texture(cls: int, size_m: float, height_m: float, res: float) -> np.ndarray:
    """The face texture of an object of class `cls`: (h, w) float32 in [0, 1]."""
    h = max(4, int(round(height_m * res)))
    w = max(4, int(round(size_m * res)))
    vv, uu = np.mgrid[0:h, 0:w].astype(np.float32) / np.float32(res)
    if cls == 0:  # red-and-white bands of a bollard
        img = np.where((vv // 0.15) % 2 == 0, 0.92, 0.12)
    elif cls == 1:  # a dark bin with a bright lid and vertical ribs
        img = np.where((uu // 0.1) % 2 == 0, 0.22, 0.32)
        img = np.where(vv < 0.12, 0.9, img)
    else:  # a checkered cabinet
        img = np.where(((uu // 0.25) + (vv // 0.25)) % 2 == 0, 0.85, 0.18)
    return np.ascontiguousarray(img, dtype=np.float32)


def place_objects(
    rng: np.random.Generator, lines: np.ndarray, B: float, P: float, nb: int, per_class: int,
) -> list[TownObject]:
    """`per_class` objects of every class on the sidewalks of the driven streets."""
    lo, hi = lines[0], lines[-1]
    sides = []
    for bi in range(nb):
        for bj in range(nb):
            x0, y0 = bi * P, bj * P
            x1, y1 = x0 + B, y0 + B
            o = OBJECT_OFFSET_M
            for (sx, sy), (dx, dy), street_c in (
                ((x0, y0 - o), (1.0, 0.0), y0 - (P - B) / 2),
                ((x1 + o, y0), (0.0, 1.0), x1 + (P - B) / 2),
                ((x0, y1 + o), (1.0, 0.0), y1 + (P - B) / 2),
                ((x0 - o, y0), (0.0, 1.0), x0 - (P - B) / 2),
            ):
                if lo - 1e-6 <= street_c <= hi + 1e-6:
                    sides.append((sx, sy, dx, dy))
    out: list[TownObject] = []
    placed: list[np.ndarray] = []
    for cls in range(len(OBJECT_CLASSES)):
        name, size, height = OBJECT_CLASSES[cls]
        n = 0
        for _ in range(200 * per_class):
            if n == per_class:
                break
            sx, sy, dx, dy = sides[int(rng.integers(0, len(sides)))]
            pos = float(rng.uniform(4.0, B - 4.0))
            c = np.array([sx + dx * pos, sy + dy * pos])
            if placed and np.linalg.norm(np.array(placed) - c, axis=1).min() < MIN_SPACING_M:
                continue
            placed.append(c)
            out.append(TownObject(len(out), cls, (float(c[0]), float(c[1]), height / 2), size,
                                  height))
            n += 1
    return out


def object_rows(objects: list[TownObject], textures: list[int], kind: int) -> list[tuple]:
    """Plane rows (p0, p1, height, double_sided, texture, s0, kind, owner) of the objects'
    four faces each, counter-clockwise so fronts face out; owner = object index."""
    rows = []
    for ob in objects:
        x, y, _ = ob.centre
        h = ob.size / 2
        c = [np.array(p, float) for p in ((x - h, y - h), (x + h, y - h), (x + h, y + h),
                                           (x - h, y + h))]
        for k in range(4):
            rows.append((c[k], c[(k + 1) % 4], ob.height, False, textures[ob.cls], 0.0, kind,
                         ob.index))
    return rows


def score_maps(
    rng: np.random.Generator, object_id: np.ndarray, object_class: np.ndarray, n_classes: int,
) -> np.ndarray:
    """Noisy per-class detector scores of one frame.

    Args:
        rng: noise source.
        object_id: (H, W) int64 index of the object each pixel sees, -1 for none.
        object_class: (n_objects,) class of each object.
        n_classes: channels.

    Returns:
        (H, W, n_classes) float32 scores in [0, 1].
    """
    H, W = object_id.shape
    out = np.zeros((H, W, n_classes), np.float32)
    seen = np.unique(object_id[object_id >= 0])
    for ob in seen:
        mask = (object_id == ob).astype(np.float32)
        blob = cv2.GaussianBlur(mask, (0, 0), BLUR_PX)
        blob /= max(float(blob.max()), 1e-6)
        for c in range(n_classes):
            if c == object_class[ob]:
                if rng.random() < P_MISS:
                    continue
                gain = rng.uniform(*CONFIDENCE)
            else:
                gain = CROSS_RESPONSE * rng.random()
            out[:, :, c] = np.maximum(out[:, :, c], blob * np.float32(gain))
    for c in range(n_classes):
        for _ in range(rng.poisson(FALSE_BLOBS_PER_FRAME)):
            u, v = rng.uniform(0, W), rng.uniform(0, H)
            s = rng.uniform(*FALSE_SIGMA_PX)
            a = rng.uniform(*FALSE_AMPLITUDE)
            r = int(3 * s) + 1
            u0, u1 = max(0, int(u) - r), min(W, int(u) + r + 1)
            v0, v1 = max(0, int(v) - r), min(H, int(v) + r + 1)
            if u1 <= u0 or v1 <= v0:
                continue
            vv, uu = np.mgrid[v0:v1, u0:u1]
            g = a * np.exp(-((uu - u) ** 2 + (vv - v) ** 2) / (2 * s * s))
            out[v0:v1, u0:u1, c] = np.maximum(out[v0:v1, u0:u1, c], g.astype(np.float32))
    out += np.abs(rng.normal(0.0, NOISE_SIGMA, out.shape)).astype(np.float32)
    return np.clip(out, 0.0, 1.0)


def classes_txt() -> str:
    """The classes.txt of the score folders: "name width_m height_m" per class."""
    return "".join(f"{n} {s:g} {h:g}\n" for n, s, h in OBJECT_CLASSES)
