"""Sparse keypoint features: OpenCV ORB / SIFT / AKAZE matches to the reference, tracked by pyramidal Lucas-Kanade.

One linearisation (solver iteration) fixes a set of K correspondences:

1. detect and describe keypoints on the 8-bit sRGB grey reference (once) and on the nominal render R(θ);
2. match nominal → reference descriptors: nearest neighbour j(i) with Lowe's ratio test d₁ < ratio · d₂, the
   mutual check i = argmin_i' d(i', j(i)), and RANSAC on the fundamental matrix (or a homography) to reject
   outliers; the fundamental matrix is used only from FUNDAMENTAL_MIN_MATCHES matches on (with few more than
   its 8-point minimal set, RANSAC fits outliers too), a homography below;
3. optionally refine each matched reference point to sub-pixel accuracy by Lucas-Kanade from the nominal
   keypoint, started at the matched detection; a match whose refinement fails, or lands more than
   ransac_threshold_px from the detection, is inconsistent and dropped.

Then f_ref = (u₁, v₁, …, u_K, v_K) [2K] are the reference coordinates, and f(I) for each (perturbed) render I are
the coordinates of the same K nominal keypoints tracked into I with cv2.calcOpticalFlowPyrLK, with a
forward-backward check; a lost track keeps its nominal coordinate (so it adds nothing to ΔF) and gets weight 0 in
`weights` [B, 2K]. Coordinates are pixels in the project's convention: (0, 0) is the top-left corner of the image,
pixel centres at +0.5 (OpenCV's keypoint coordinates + 0.5).
"""

from __future__ import annotations

import math

import cv2
import numpy as np
import torch

from .base import FeatureError, check_image, to_gray8

DETECTORS = ("orb", "sift", "akaze")
TRACKINGS = ("flow",)
RANSAC_MODELS = ("fundamental", "homography")
FUNDAMENTAL_MIN_MATCHES = 16  # twice the 8-point minimal set, so that RANSAC has redundancy to find outliers


def make_detector(name: str, max_keypoints: int) -> tuple[cv2.Feature2D, bool]:
    """The OpenCV detector-descriptor `name` and whether its descriptors are binary (Hamming distance)."""
    if name == "surf":
        raise ValueError("detector: SURF is patented and not in OpenCV's free build (opencv-python-headless); "
                         f"use one of {DETECTORS}")
    if name == "orb":
        return cv2.ORB_create(nfeatures=max_keypoints), True
    if name == "sift":
        return cv2.SIFT_create(nfeatures=max_keypoints), False
    if name == "akaze":
        # OpenCV 4 has AKAZE in its main module; OpenCV 5 moved it to the contrib build's xfeatures2d.
        create = getattr(cv2, "AKAZE_create", None) or getattr(getattr(cv2, "xfeatures2d", None), "AKAZE_create", None)
        if create is None:
            raise ValueError(f"detector: AKAZE is not in this OpenCV build ({cv2.__version__}; OpenCV 5 moved it to "
                             "opencv-contrib-python-headless); install opencv-python-headless<5 or the contrib build, "
                             "or use 'orb' or 'sift'")
        return create(), True
    raise ValueError(f"detector: expected one of {DETECTORS}, got {name!r}")


def descriptor_distances(a: np.ndarray, b: np.ndarray, binary: bool) -> np.ndarray:
    """Distances d [Na, Nb] between descriptors a [Na, D], b [Nb, D]: Hamming over the bits of uint8 binary
    descriptors, Euclidean for float ones."""
    if len(a) == 0 or len(b) == 0:
        return np.zeros((len(a), len(b)), np.float32)
    if binary:
        A = np.unpackbits(a, axis=1).astype(np.float32)
        B = np.unpackbits(b, axis=1).astype(np.float32)
        return A @ (1.0 - B).T + (1.0 - A) @ B.T
    a, b = a.astype(np.float32), b.astype(np.float32)
    d2 = (a * a).sum(1)[:, None] + (b * b).sum(1)[None, :] - 2.0 * a @ b.T
    return np.sqrt(np.maximum(d2, 0.0))


def match_descriptors(d: np.ndarray, ratio: float, mutual: bool) -> tuple[np.ndarray, np.ndarray, int]:
    """Matches (i, j(i)) from distances d [Na, Nb]: Lowe's ratio test d₁ < ratio · d₂, then (mutual=True) keep
    i = argmin_i' d[i', j(i)]. Returns index arrays i, j and the count that passed the ratio test."""
    if d.shape[0] == 0 or d.shape[1] < 2:
        empty = np.zeros(0, dtype=np.int64)
        return empty, empty, 0
    i = np.arange(d.shape[0])
    j = d.argmin(1)
    d12 = np.partition(d, 1, axis=1)[:, :2]
    keep = d12[:, 0] < ratio * d12[:, 1]
    n_ratio = int(keep.sum())
    if mutual:
        keep &= d.argmin(0)[j] == i
    return i[keep], j[keep], n_ratio


class KeypointFeatures:
    """Sparse keypoint coordinates, f [B, 2K] (see the module docstring for the pipeline).

    detector: "orb" | "sift" | "akaze" ("surf" raises: not in OpenCV's free build). max_keypoints: the strongest
    kept per image. ratio: Lowe's ratio. mutual: mutual nearest-neighbour check. ransac: reject outliers with
    RANSAC on `ransac_model` ("fundamental": general 3-D motion, falls back to "homography" below 16 matches),
    inlier threshold ransac_threshold_px pixels. tracking: "flow" (pyramidal Lucas-Kanade from the nominal render,
    window flow_window pixels, flow_levels pyramid levels, forward-backward error below max_fb_error_px).
    min_matches: fewer surviving correspondences raise FeatureError. refine_reference: sub-pixel reference
    coordinates by Lucas-Kanade (step 3).

    Images are linear radiance [H, W, C] / [B, H, W, C]; they are converted to 8-bit sRGB grey (base.to_gray8).
    After each call, `weights` [B, 2K] holds 1 for tracked coordinates and 0 for lost ones.
    """

    differentiable = False

    def __init__(self, detector: str = "orb", max_keypoints: int = 500, ratio: float = 0.8, mutual: bool = True,
                 ransac: bool = True, ransac_threshold_px: float = 3.0, tracking: str = "flow", min_matches: int = 6,
                 ransac_model: str = "fundamental", refine_reference: bool = True, flow_window: int = 21,
                 flow_levels: int = 3, max_fb_error_px: float = 1.0):
        if not isinstance(max_keypoints, int) or max_keypoints < 1:
            raise ValueError(f"max_keypoints: expected a positive integer, got {max_keypoints!r}")
        detector = detector.lower() if isinstance(detector, str) else detector
        self._detector, self._binary = make_detector(detector, max_keypoints)
        if not 0 < ratio <= 1:
            raise ValueError(f"ratio: expected 0 < ratio <= 1, got {ratio!r}")
        if not (math.isfinite(ransac_threshold_px) and ransac_threshold_px > 0):
            raise ValueError(f"ransac_threshold_px: expected a positive number of pixels, got {ransac_threshold_px!r}")
        if tracking not in TRACKINGS:
            raise ValueError(f"tracking: expected one of {TRACKINGS}, got {tracking!r}")
        if ransac_model not in RANSAC_MODELS:
            raise ValueError(f"ransac_model: expected one of {RANSAC_MODELS}, got {ransac_model!r}")
        if not isinstance(min_matches, int) or min_matches < 1:
            raise ValueError(f"min_matches: expected a positive integer, got {min_matches!r}")
        if not isinstance(flow_window, int) or flow_window < 3:
            raise ValueError(f"flow_window: expected an integer >= 3 (pixels), got {flow_window!r}")
        if not isinstance(flow_levels, int) or flow_levels < 0:
            raise ValueError(f"flow_levels: expected an integer >= 0, got {flow_levels!r}")
        if not max_fb_error_px > 0:
            raise ValueError(f"max_fb_error_px: expected a positive number of pixels, got {max_fb_error_px!r}")
        self.detector, self.max_keypoints, self.ratio, self.mutual = detector, max_keypoints, ratio, mutual
        self.ransac, self.ransac_threshold_px, self.ransac_model = ransac, float(ransac_threshold_px), ransac_model
        self.tracking, self.min_matches, self.refine_reference = tracking, min_matches, refine_reference
        self.max_fb_error_px = float(max_fb_error_px)
        self._lk = dict(winSize=(flow_window, flow_window), maxLevel=flow_levels,
                        criteria=(cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 30, 0.01))
        self._size: tuple[int, int] | None = None
        self._ref: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None  # grey [H, W], points [N, 2], descriptors
        self._nominal_gray: np.ndarray | None = None
        self._device = torch.device("cpu")
        self._p_ref: np.ndarray | None = None  # matched reference points [K, 2] (OpenCV coordinates)
        self._p0: np.ndarray | None = None     # matched nominal points [K, 2] (OpenCV coordinates)
        self.weights: torch.Tensor | None = None

    # ---- detection and matching ---------------------------------------------------------------------------
    def _describe(self, gray: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Keypoints [N, 2] (OpenCV pixel coordinates, float32) and descriptors [N, D] of a grey uint8 image."""
        kps = self._detector.detect(gray, None)
        strongest = np.argsort([-kp.response for kp in kps], kind="stable")[: self.max_keypoints]
        kps, des = self._detector.compute(gray, [kps[k] for k in strongest])
        if des is None or len(kps) == 0:
            return np.zeros((0, 2), np.float32), np.zeros((0, 32), np.uint8 if self._binary else np.float32)
        return cv2.KeyPoint_convert(kps).reshape(-1, 2).astype(np.float32), des

    def _inliers(self, p: np.ndarray, q: np.ndarray) -> np.ndarray:
        """RANSAC inlier mask [K] bool of correspondences p → q [K, 2]."""
        if self.ransac_model == "fundamental" and len(p) >= FUNDAMENTAL_MIN_MATCHES:
            _, mask = cv2.findFundamentalMat(p, q, cv2.FM_RANSAC, self.ransac_threshold_px, 0.999)
        elif len(p) >= 4:
            _, mask = cv2.findHomography(p, q, cv2.RANSAC, self.ransac_threshold_px)
        else:
            mask = None
        return np.zeros(len(p), bool) if mask is None else mask.ravel().astype(bool)

    def _track(self, gray0: np.ndarray, gray1: np.ndarray, p0: np.ndarray,
               p1_init: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Lucas-Kanade tracks of points p0 [K, 2] from gray0 into gray1: positions [K, 2] and validity [K] bool
        (converged both ways, forward-backward error < max_fb_error_px, inside the image)."""
        flags = 0 if p1_init is None else cv2.OPTFLOW_USE_INITIAL_FLOW
        p0c = p0.reshape(-1, 1, 2)
        init = p0c.copy() if p1_init is None else p1_init.reshape(-1, 1, 2).copy()
        p1, st1, _ = cv2.calcOpticalFlowPyrLK(gray0, gray1, p0c, init, flags=flags, **self._lk)
        pb, st2, _ = cv2.calcOpticalFlowPyrLK(gray1, gray0, p1, p0c.copy(), flags=cv2.OPTFLOW_USE_INITIAL_FLOW,
                                              **self._lk)
        p1, pb = p1.reshape(-1, 2), pb.reshape(-1, 2)
        H, W = gray1.shape
        inside = (p1[:, 0] >= 0) & (p1[:, 0] <= W - 1) & (p1[:, 1] >= 0) & (p1[:, 1] <= H - 1)
        fb = np.linalg.norm(pb - p0, axis=1) < self.max_fb_error_px
        return p1, (st1.ravel() == 1) & (st2.ravel() == 1) & fb & inside

    # ---- the Features protocol ----------------------------------------------------------------------------
    def set_reference(self, image: torch.Tensor) -> None:
        """Detect and describe keypoints on the reference image [H, W, C] (linear, converted to 8-bit sRGB grey)."""
        gray = to_gray8(check_image(image, "image", batched=False))
        points, des = self._describe(gray)
        if len(points) < self.min_matches:
            raise FeatureError(f"{self.detector}: only {len(points)} keypoints detected in the reference image "
                               f"(min_matches={self.min_matches}); is it blank or textureless?")
        self._size, self._ref = gray.shape, (gray, points, des)
        self._p_ref = self._p0 = self._nominal_gray = None

    def linearize(self, nominal: torch.Tensor) -> None:
        """Match the render at the current estimate, nominal [H, W, C], to the reference and fix the K matches.

        Raises FeatureError, with the count left after each stage, when fewer than min_matches survive.
        """
        gray = to_gray8(self._check_size(check_image(nominal, "nominal", batched=False)[None], "nominal")[0])
        gray_ref, q, des_ref = self._ref
        p, des = self._describe(gray)
        i, j, n_ratio = match_descriptors(descriptor_distances(des, des_ref, self._binary), self.ratio, self.mutual)
        p, q = p[i], q[j]
        n_mutual = len(p)
        if self.ransac and len(p) > 0:
            keep = self._inliers(p, q)
            p, q = p[keep], q[keep]
        n_ransac = len(p)
        if self.refine_reference and len(p) > 0:
            q_lk, ok = self._track(gray, gray_ref, p, q)
            ok &= np.linalg.norm(q_lk - q, axis=1) < self.ransac_threshold_px
            p, q = p[ok], q_lk[ok]
        if len(p) < self.min_matches:
            raise FeatureError(
                f"{self.detector}: only {len(p)} matches survived, min_matches={self.min_matches} needed "
                f"({len(self._ref[1])} keypoints in the reference, {len(des)} in the nominal render, {n_ratio} after "
                f"the ratio test, {n_mutual} after the mutual check, {n_ransac} after RANSAC, {len(p)} after the "
                "sub-pixel refinement)")
        self._nominal_gray, self._p0, self._p_ref, self._device = gray, p, q, nominal.device

    def __call__(self, images: torch.Tensor) -> torch.Tensor:
        """Coordinates f [B, 2K] (pixels, (u₁, v₁, …)) of the K matched nominal keypoints tracked into each image
        [B, H, W, C]; sets `weights` [B, 2K] (0 for lost tracks, whose coordinates stay the nominal ones)."""
        x = self._check_size(check_image(images, "images", batched=True), "images")
        if self._p0 is None:
            raise RuntimeError("KeypointFeatures: call linearize(nominal) before evaluating features")
        tracks = [self._track(self._nominal_gray, to_gray8(I), self._p0) for I in x]
        p1 = np.stack([np.where(ok[:, None], p, self._p0) for p, ok in tracks])
        valid = np.stack([ok for _, ok in tracks])
        self.weights = torch.from_numpy(np.repeat(valid, 2, axis=1).astype(np.float32)).to(x.device)
        return torch.from_numpy(p1.reshape(len(x), -1) + 0.5).to(device=x.device, dtype=torch.float32)

    def reference(self) -> torch.Tensor:
        """f_ref [2K]: the reference coordinates of the K matches (pixels, (u₁, v₁, …)), on the nominal's device."""
        if self._p_ref is None:
            raise RuntimeError("KeypointFeatures: call linearize(nominal) before reference()")
        return torch.from_numpy(self._p_ref.reshape(-1) + 0.5).to(device=self._device, dtype=torch.float32)

    @property
    def num_matches(self) -> int:
        """K, the number of correspondences fixed by the last `linearize` (0 before it)."""
        return 0 if self._p0 is None else len(self._p0)

    @property
    def nominal_points(self) -> torch.Tensor:
        """The K matched keypoints in the nominal render [K, 2] (pixels, project convention)."""
        if self._p0 is None:
            raise RuntimeError("KeypointFeatures: call linearize(nominal) first")
        return torch.from_numpy(self._p0 + 0.5)

    def _check_size(self, images: torch.Tensor, name: str) -> torch.Tensor:
        if self._ref is None:
            raise RuntimeError("KeypointFeatures: call set_reference(image) first")
        if tuple(images.shape[1:3]) != self._size:
            raise ValueError(f"{name}: expected images of the reference's size {list(self._size)}, "
                             f"got {list(images.shape[1:3])}")
        return images
