"""Real photographs that ship inside registry packages (no downloads), and the train / held-out split.

Sources and licences (as the packages document them):
  * scikit-image 0.26 ``skimage/data`` (see its README / ``skimage.data`` docstrings): astronaut (NASA, public
    domain), camera (CC0, Lav Varshney), coffee (CC0, Rachel Michetti), chelsea (CC0, Stefan van der Walt),
    rocket (NASA, public domain), hubble_deep_field (NASA, public domain), retina (CC BY 4.0, Häggström),
    immunohistochemistry "ihc" (public domain), brick / grass / gravel (CC0, Dwight Wagner / Pixabay),
    coins (public domain, Walters Art Museum), moon (unknown, shipped by skimage), clock_motion, color, page, text
    (skimage's own test images), motorcycle_left / motorcycle_right + disparity (Middlebury 2014 stereo,
    Scharstein et al. GCPR 2014; "free to use for research").
  * scikit-learn 1.9 ``sklearn/datasets/images``: china.jpg and flower.jpg (CC BY 2.0, Flickr: "Sightseeing in
    the Summer Palace" by Sean, "Flower" by Paul Bunyan, per sklearn's README.txt).
  * matplotlib 3.11 ``mpl-data/sample_data``: grace_hopper.jpg (public domain, US Navy).

Held out (never used for training; the quality script builds its pairs from these): astronaut, coffee, chelsea,
and the motorcycle stereo pair.
"""
from __future__ import annotations

import os
from typing import Dict, List

import numpy as np


def _skimage_dir() -> str:
    import skimage

    return os.path.join(os.path.dirname(skimage.__file__), "data")


def _sources() -> Dict[str, str]:
    sk = _skimage_dir()
    out = {}
    for name in ("astronaut.png", "camera.png", "coffee.png", "chelsea.png", "rocket.jpg", "hubble_deep_field.jpg",
                 "retina.jpg", "ihc.png", "brick.png", "grass.png", "gravel.png", "coins.png", "moon.png",
                 "clock_motion.png", "color.png", "page.png", "text.png", "motorcycle_left.png",
                 "motorcycle_right.png"):
        out[os.path.splitext(name)[0]] = os.path.join(sk, name)
    try:
        import sklearn

        d = os.path.join(os.path.dirname(sklearn.__file__), "datasets", "images")
        out["china"] = os.path.join(d, "china.jpg")
        out["flower"] = os.path.join(d, "flower.jpg")
    except ImportError:
        pass
    try:
        import matplotlib

        out["grace_hopper"] = os.path.join(matplotlib.get_data_path(), "sample_data", "grace_hopper.jpg")
    except ImportError:
        pass
    return out


HELD_OUT = ("astronaut", "coffee", "chelsea", "motorcycle_left", "motorcycle_right")


def path_of(name: str) -> str:
    return _sources()[name]


def training_names() -> List[str]:
    return sorted(n for n in _sources() if n not in HELD_OUT)


def load_rgb(name: str) -> np.ndarray:
    """(H, W, 3) uint8 RGB."""
    import cv2

    img = cv2.imread(path_of(name), cv2.IMREAD_COLOR)
    if img is None:
        raise FileNotFoundError(path_of(name))
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
