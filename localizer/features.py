"""Local features: OpenCV SIFT made RootSIFT, keypoints in COLMAP's pixel convention."""

from __future__ import annotations

import cv2
import numpy as np

confs = {
    # below 200 keypoints (a blank wall from close by) detect again at a 4x lower contrast
    "sift": {"max_keypoints": 2048, "contrast_threshold": 0.02, "edge_threshold": 10,
             "min_keypoints": 200, "fallback_contrast_threshold": 0.005},
    "sift-1k": {"max_keypoints": 1024, "contrast_threshold": 0.04, "edge_threshold": 10},
}


def root_sift(descriptors: np.ndarray) -> np.ndarray:
    """RootSIFT (Arandjelović & Zisserman 2012): L1-normalise, square root; unit L2 norm."""
    d = np.asarray(descriptors, dtype=np.float32)
    d = d / np.maximum(np.abs(d).sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(d)


def to_gray(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def make_extractor(name: str):
    """The extractor of a features preset: a callable image → (keypoints N×2 in COLMAP
    pixels, unit descriptors N×D float32, strengths N), strongest first."""
    params = dict(confs[name])
    kind = params.pop("extractor", "sift")
    return EXTRACTORS[kind](**params)


class SiftExtractor:
    """SIFT keypoints (strongest first, at most `max_keypoints`) with RootSIFT descriptors.

    With `min_keypoints`, an image on which fewer are found (a blank wall from close by) is
    detected again at `fallback_contrast_threshold`, so faint texture is used only where
    there is nothing else."""

    def __init__(self, max_keypoints: int = 2048, contrast_threshold: float = 0.02,
                 edge_threshold: float = 10, min_keypoints: int = 0,
                 fallback_contrast_threshold: float = 0.005) -> None:
        self.max_keypoints, self.min_keypoints = int(max_keypoints), int(min_keypoints)
        self._sift = cv2.SIFT_create(nfeatures=self.max_keypoints,
                                     contrastThreshold=contrast_threshold,
                                     edgeThreshold=edge_threshold)
        self._fallback = cv2.SIFT_create(nfeatures=self.max_keypoints,
                                         contrastThreshold=fallback_contrast_threshold,
                                         edgeThreshold=edge_threshold)

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(keypoints N×2 in COLMAP pixels, RootSIFT N×128 float32, responses N)."""
        gray = to_gray(image)
        keypoints, descriptors = self._sift.detectAndCompute(gray, None)
        if len(keypoints) < self.min_keypoints:
            keypoints, descriptors = self._fallback.detectAndCompute(gray, None)
        if descriptors is None or not keypoints:
            return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), np.zeros(0)
        xy = np.array([k.pt for k in keypoints], dtype=np.float32) + 0.5  # OpenCV → COLMAP
        response = np.array([k.response for k in keypoints], dtype=np.float32)
        order = np.argsort(-response, kind="stable")[: self.max_keypoints]
        return xy[order], root_sift(descriptors[order]), response[order]


EXTRACTORS = {"sift": SiftExtractor}  # a preset's "extractor" names one (default "sift")
