"""Local features: OpenCV SIFT made RootSIFT, keypoints in COLMAP's pixel convention."""

from __future__ import annotations

import cv2
import numpy as np

confs = {
    # below 200 keypoints (a blank wall from close by) detect again at a 4x lower contrast
    "sift": {"max_keypoints": 2048, "contrast_threshold": 0.02, "edge_threshold": 10,
             "min_keypoints": 200, "fallback_contrast_threshold": 0.005},
    "sift-1k": {"max_keypoints": 1024, "contrast_threshold": 0.04, "edge_threshold": 10},
    # InLoc-like dense features: ~1,900 RootSIFT on a 6 px grid at 320 px wide
    "dense": {"extractor": "dense", "width": 320, "step": 6, "bin_size": 4},
}


def as_float32(descriptors: np.ndarray) -> np.ndarray:
    """Descriptors as float32, the stores' float16 ones converted by OpenCV: the same bits
    as numpy's `astype` (every float16 value checked) in a ninth of its time, which matters
    where a query's descriptors meet a hundred database images'."""
    array = np.asarray(descriptors)
    if array.dtype == np.float16 and array.ndim == 2 and array.size:
        return cv2.multiply(array, 1.0, dtype=cv2.CV_32F)
    return np.asarray(array, np.float32)


def root_sift(descriptors: np.ndarray) -> np.ndarray:
    """RootSIFT (Arandjelović & Zisserman 2012): L1-normalise, square root; unit L2 norm."""
    d = np.asarray(descriptors, dtype=np.float32)
    d = d / np.maximum(np.abs(d).sum(axis=1, keepdims=True), 1e-12)
    return np.sqrt(d)


def dense_sift(gray: np.ndarray, grid: np.ndarray, bin_size: int = 8,
               with_energy: bool = False, fast: bool = False):
    """SIFT descriptors (4×4 spatial bins of `bin_size` px, 8 orientations) at integer grid
    points, computed densely as vl_dsift does: orientation channels with linear binning,
    a separable triangular spatial filter, then sampling. Returns RootSIFT, N×128 (and with
    `with_energy` each histogram's L2 norm before normalisation: ~0 on a blank surface).

    The 8 channels are built in one scatter and sampled in one gather (the same values as
    channel by channel, to float rounding, in 0.7 of the time); each is filtered as its own
    contiguous plane, as OpenCV gives the same bits for that whatever the buffer's
    alignment (an interleaved H×W×8 image did not: scores differed in the 8th digit between
    two calls on the same image).

    `fast` (pose verification's): gradient angles from OpenCV's `phase` (within 0.01° of
    `arctan2`, in a twentieth of its time; vl_dsift takes them from a fast arctangent too),
    and magnitudes from numpy, whose bits do not depend on the calling thread (OpenCV's
    `magnitude` differs in the last bit between the main thread and another)."""
    g = cv2.GaussianBlur(gray.astype(np.float32), (0, 0), bin_size / 6.0)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=1)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=1)
    if fast:
        magnitude = np.sqrt(gx * gx + gy * gy).ravel()
        orientation = cv2.phase(gx, gy).ravel() * np.float32(8 / (2 * np.pi))  # in [0, 8]
    else:
        magnitude = cv2.magnitude(gx, gy).ravel()
        orientation = np.arctan2(gy, gx).ravel() * np.float32(8 / (2 * np.pi))  # in [-4, 4]
        orientation[orientation < 0] += 8
    floor = np.floor(orientation)
    upper = magnitude * (orientation - floor)  # the share of the next orientation bin
    channels = _orientation_channels(magnitude - upper, upper, floor)
    kernel = (1.0 - np.abs(np.arange(-bin_size + 1, bin_size)) / bin_size).astype(np.float32)
    smooth = cv2.merge([cv2.sepFilter2D(plane.reshape(gray.shape), -1, kernel, kernel,
                                        borderType=cv2.BORDER_REPLICATE) for plane in channels])
    offsets = ((np.arange(4) - 1.5) * bin_size).astype(np.intp)
    xs = grid[:, 0][:, None] + offsets[None, :]  # N×4
    ys = grid[:, 1][:, None] + offsets[None, :]
    pixels = (ys[:, :, None] * gray.shape[1] + xs[:, None, :]).ravel()  # N·4·4, row-major
    desc = np.take(smooth.reshape(-1, 8), pixels, axis=0).reshape(len(grid), 128)
    desc, energy = _normalised_sift(desc)
    return (desc, energy) if with_energy else desc


def _orientation_channels(lower: np.ndarray, upper: np.ndarray, floor: np.ndarray
                          ) -> np.ndarray:
    """8×N planes: each pixel's `lower` share in orientation bin `floor` (mod 8), its
    `upper` share in the next. Written through flat indices (a 2-D fancy-index scatter with
    int64 modulo took three times as long), the same values."""
    n = len(floor)
    low = floor.astype(np.int32)
    low[low == 8] = 0  # an orientation of exactly 8 is bin 0
    flat = np.zeros(8 * n, np.float32)
    index = low.astype(np.intp) * n
    index += np.arange(n)
    flat[index] = lower
    index += n  # the next bin's plane, bin 7's next being bin 0
    index[low == 7] -= 8 * n
    flat[index] = upper
    return flat.reshape(8, n)


def _normalised_sift(desc: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """RootSIFT of raw SIFT histograms (non-negative; normalised in place), and each
    histogram's L2 norm (its gradient energy)."""
    norms = np.linalg.norm(desc, axis=1)
    desc /= np.maximum(norms, 1e-12)[:, None]
    np.minimum(desc, np.float32(0.2), out=desc)  # SIFT's clamp against large magnitudes
    desc /= np.maximum(desc.sum(axis=1, keepdims=True), 1e-12)  # root_sift's, in place
    return np.sqrt(desc, out=desc), norms


def to_gray(image: np.ndarray) -> np.ndarray:
    return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY) if image.ndim == 3 else image


def make_extractor(name: str):
    """The extractor of a features preset: a callable image → (keypoints N×2 in COLMAP
    pixels, unit descriptors N×D float32, strengths N), strongest first."""
    params = dict(confs[name])
    kind = params.pop("extractor", "sift")
    return EXTRACTORS[kind](**params)


class DenseExtractor:
    """RootSIFT on a regular grid (InLoc's dense features, classical): the image resized to
    `width`, a descriptor every `step` px with bins of `bin_size` px; keypoints in the full
    image's COLMAP pixels, ordered by gradient energy (strongest first), grid points on a
    blank surface (energy below `min_energy` of the image's strongest) left out."""

    def __init__(self, width: int = 320, step: int = 6, bin_size: int = 4,
                 min_energy: float = 0.02) -> None:
        self.width, self.step, self.bin_size = int(width), int(step), int(bin_size)
        self.min_energy = float(min_energy)

    def __call__(self, image: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        gray = to_gray(image)
        h, w = gray.shape[:2]
        scale = self.width / w
        small = cv2.resize(gray, (self.width, max(1, round(h * scale))),
                           interpolation=cv2.INTER_AREA)
        half = 2 * self.bin_size
        xs = np.arange(half, small.shape[1] - half + 1, self.step)
        ys = np.arange(half, small.shape[0] - half + 1, self.step)
        grid = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
        if len(grid) == 0:
            return np.zeros((0, 2), np.float32), np.zeros((0, 128), np.float32), np.zeros(0)
        desc, energy = dense_sift(small.astype(np.float32), grid, self.bin_size,
                                  with_energy=True)
        keep = np.flatnonzero(energy > self.min_energy * max(float(energy.max()), 1e-12))
        keep = keep[np.argsort(-energy[keep], kind="stable")]
        factors = np.array([w / small.shape[1], h / small.shape[0]], np.float32)
        xy = (grid[keep].astype(np.float32) + 0.5) * factors  # pixel centres, COLMAP
        return xy, desc[keep].astype(np.float32), energy[keep].astype(np.float32)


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


# a preset's "extractor" names one (default "sift")
EXTRACTORS = {"sift": SiftExtractor, "dense": DenseExtractor}
