"""The synthetic protocol of Chandraker & Kriegman (2008), Sec. 6.1, and its error measures.

Exemplars are random in the cube [-1, 1]^3, the coefficients alpha are random in [0, 1]
normalized to sum(alpha) = 1, the camera (two affine rows a_r = (a_r1, a_r2, a_r3, t_r)) has
entries uniform in [-1, 1], and Gaussian noise of a given percentage of the image size is
added to the image coordinates; an outlier is a point moved by 10 % of the image size (in a
uniformly random direction). The image size is the larger side of the noise-free image's
bounding box. ``orthographic=True`` draws a weak-perspective camera instead (rows s R_12 with
a random rotation and s uniform in [0.5, 1.5]), the problem Shape* solves.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from ..rotations import random_rotation


@dataclass(frozen=True)
class BilinearScene:
    keypoints: np.ndarray     # (N, 2) observed
    clean: np.ndarray         # (N, 2) noise-free image
    exemplars: np.ndarray     # (m, N, 3) the basis
    alpha: np.ndarray         # (m,) true coefficients, sum 1
    camera: np.ndarray        # (2, 3) true camera rows
    offset: np.ndarray        # (2,) true offset t
    outliers: np.ndarray      # (N,) bool
    image_size: float

    @property
    def shape(self) -> np.ndarray:
        return np.tensordot(self.alpha, self.exemplars, axes=1)


def sec61_scene(num_exemplars: int, num_points: int, noise_percent: float, rng: np.random.Generator,
                outlier_fraction: float = 0.0, orthographic: bool = False) -> BilinearScene:
    """One trial of Sec. 6.1 (see the module docstring)."""
    exemplars = rng.uniform(-1.0, 1.0, size=(num_exemplars, num_points, 3))
    alpha = rng.uniform(0.0, 1.0, size=num_exemplars)
    alpha /= alpha.sum()
    if orthographic:
        camera = rng.uniform(0.5, 1.5) * random_rotation(rng)[:2]
        offset = rng.uniform(-1.0, 1.0, size=2)
    else:
        affine = rng.uniform(-1.0, 1.0, size=(2, 4))
        camera, offset = affine[:, :3], affine[:, 3]
    clean = np.tensordot(alpha, exemplars, axes=1) @ camera.T + offset
    image_size = float(np.max(clean.max(axis=0) - clean.min(axis=0)))
    keypoints = clean + noise_percent / 100.0 * image_size * rng.normal(size=clean.shape)
    outliers = np.zeros(num_points, dtype=bool)
    count = int(round(outlier_fraction * num_points))
    if count:
        chosen = rng.choice(num_points, size=count, replace=False)
        angle = rng.uniform(0.0, 2.0 * np.pi, size=count)
        keypoints[chosen] += 0.1 * image_size * np.stack([np.cos(angle), np.sin(angle)], axis=1)
        outliers[chosen] = True
    return BilinearScene(keypoints, clean, exemplars, alpha, camera, offset, outliers, image_size)


def sec61_errors(scene: BilinearScene, camera, offset, alpha) -> dict:
    """The error measures of Sec. 6.1 for an estimate (camera rows (2, 3), offset (2,), alpha (m,)).

    reprojection: RMS distance between the estimate's image and the observed keypoints;
    camera: sqrt(sum_k (a_k - a_hat_k)^2 / (n |a_hat|)) over the 8 entries of both affine rows;
    coefficients: sqrt(sum_i (alpha_i - alpha_hat_i)^2 / (m sum_i alpha_hat_i));
    shape_3d: RMS distance between the estimated and true 3D points.
    """
    camera = np.asarray(camera, dtype=float).reshape(2, 3)
    alpha = np.asarray(alpha, dtype=float)
    shape = np.tensordot(alpha, scene.exemplars, axes=1)
    image = shape @ camera.T + np.asarray(offset, dtype=float)
    estimate_rows = np.hstack([camera, np.asarray(offset, dtype=float)[:, None]]).ravel()
    true_rows = np.hstack([scene.camera, scene.offset[:, None]]).ravel()
    m = len(alpha)
    return {
        'reprojection': float(np.sqrt(np.mean(np.sum((image - scene.keypoints) ** 2, axis=1)))),
        'camera': float(np.sqrt(np.sum((estimate_rows - true_rows) ** 2)
                                / (len(true_rows) * np.linalg.norm(true_rows)))),
        'coefficients': float(np.sqrt(np.sum((alpha - scene.alpha) ** 2) / (m * scene.alpha.sum()))),
        'shape_3d': float(np.sqrt(np.mean(np.sum((shape - scene.shape) ** 2, axis=1)))),
    }
