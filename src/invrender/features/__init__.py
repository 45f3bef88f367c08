"""Feature extractors f = F(R(θ)) for the pose pipeline: dense pixels, sparse keypoints, CNN activations."""

from __future__ import annotations

from .base import FeatureError, Features
from .deep import DeepFeatures
from .keypoints import DETECTORS, KeypointFeatures
from .pixels import KINDS, DenseFeatures

NAMES = (*KINDS, *DETECTORS, "mobilenet_v2")


def make_features(name: str, **kw) -> Features:
    """The extractor called `name` (what the CLI's --features passes), built with keyword arguments `kw`:
    "intensity" | "rgb" | "gradient" | "edge_distance" → DenseFeatures(kind=name, **kw);
    "orb" | "sift" | "akaze" → KeypointFeatures(detector=name, **kw) ("surf" raises: not in OpenCV's free build);
    "mobilenet_v2" → DeepFeatures(weights="mobilenet_v2", **kw)."""
    key = name.lower() if isinstance(name, str) else name
    if key in KINDS:
        return DenseFeatures(kind=key, **kw)
    if key in (*DETECTORS, "surf"):
        return KeypointFeatures(detector=key, **kw)
    if key == "mobilenet_v2":
        return DeepFeatures(weights="mobilenet_v2", **kw)
    raise ValueError(f"name: expected one of {NAMES}, got {name!r}")


__all__ = ["DeepFeatures", "DenseFeatures", "FeatureError", "Features", "KeypointFeatures", "NAMES", "make_features"]
