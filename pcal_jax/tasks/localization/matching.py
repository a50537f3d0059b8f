"""Local features and matching: OpenCV SIFT on the equirectangular image (SuperPoint replaced).

SuperPoint/SuperGlue weights cannot be downloaded here; SIFT from ``opencv-python-headless``
(the ``localization`` extra) runs on the whole equirectangular panorama. Keypoints are
returned in this project's pixel convention (centres on integers, DESIGN.md §2); OpenCV's
keypoint coordinates already put the first pixel's centre at 0.
"""

from __future__ import annotations

from typing import Optional, Tuple

import numpy as np

__all__ = ["require_cv2", "sift_features", "match_descriptors"]


def require_cv2():
    """The ``cv2`` module, or an ImportError naming the extra that installs it."""
    try:
        import cv2  # lazy: optional extra (localization)
    except ImportError as error:  # pragma: no cover - depends on the install
        raise ImportError('local features need OpenCV: pip install -e ".[localization]" '
                          "(opencv-python-headless)") from error
    return cv2


def sift_features(image: np.ndarray, mask: Optional[np.ndarray] = None, *, max_features: int = 4000,
                  contrast_threshold: float = 0.02) -> Tuple[np.ndarray, np.ndarray]:
    """SIFT keypoints and descriptors of one panorama.

    Args:
      image: (H, W, 3) float RGB in [0, 1].
      mask: optional (H, W) bool: detect only where True (e.g. a synthetic view's valid pixels).
      max_features: keep at most this many, strongest first.
      contrast_threshold: OpenCV's (default 0.04); lower finds more in flat synthetic rooms.

    Returns:
      ``(xy (K, 2) float64, descriptors (K, 128) float32)``; K may be 0.
    """
    cv2 = require_cv2()
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[-1] != 3:
        raise ValueError(f"sift_features: image must be (H, W, 3), got shape {image.shape}")
    grey = np.clip(np.asarray(image, np.float32) @ np.array([0.299, 0.587, 0.114], np.float32), 0.0, 1.0)
    grey = np.round(grey * 255).astype(np.uint8)
    if mask is not None:
        mask = np.asarray(mask)
        if mask.shape != grey.shape:
            raise ValueError(f"sift_features: mask must be {grey.shape}, got {mask.shape}")
        mask = mask.astype(np.uint8) * 255
    sift = cv2.SIFT_create(nfeatures=max_features, contrastThreshold=contrast_threshold)
    keypoints, descriptors = sift.detectAndCompute(grey, mask)
    if descriptors is None or not keypoints:
        return np.zeros((0, 2)), np.zeros((0, 128), np.float32)
    return np.array([kp.pt for kp in keypoints], np.float64), descriptors.astype(np.float32)


def match_descriptors(a: np.ndarray, b: np.ndarray, *, ratio: float = 0.8) -> np.ndarray:
    """Mutual nearest neighbours of two descriptor sets passing Lowe's ratio test.

    Args:
      a: (Ka, D) and b: (Kb, D) descriptors.

    Returns:
      (M, 2) int index pairs (i into a, j into b); M = 0 when either side has < 2 descriptors.
    """
    cv2 = require_cv2()
    if len(a) < 2 or len(b) < 2:
        return np.zeros((0, 2), np.int64)
    matcher = cv2.BFMatcher(cv2.NORM_L2)
    forward = matcher.knnMatch(a, b, k=2)
    backward = {m.queryIdx: m.trainIdx for m in matcher.match(b, a)}
    pairs = [(m.queryIdx, m.trainIdx) for m, n in (p for p in forward if len(p) == 2)
             if m.distance < ratio * n.distance and backward.get(m.trainIdx) == m.queryIdx]
    return np.array(pairs, np.int64).reshape(-1, 2)
