"""The solver demo: Shape* and Shape# on synthetic problems (Sec. 7.1 protocol), with certificates."""
from __future__ import annotations

import sys

import numpy as np

from ..gnc import ShapeSharp
from ..rotations import random_rotation, rotation_angle_deg
from ..shape_star import ShapeStar


def main(argv=None) -> int:
    rng = np.random.default_rng(0)
    num_shapes, num_points, noise = 5, 100, 0.01
    basis = rng.normal(size=(num_shapes, num_points, 3))
    star, sharp = ShapeStar(basis), ShapeSharp(basis, noise_bound=0.05)
    print(f'Synthetic problems: K = {num_shapes} basis shapes, N = {num_points} keypoints, noise {noise}')
    print(f'{"solver":12} {"outliers":>8} {"certified":>9} {"rel. gap":>9} {"rot. err":>9} '
          f'{"coef. err":>9} {"time":>7}')
    for outlier_rate in (0.0, 0.3, 0.5, 0.7):
        coefficients = rng.uniform(0, 1, num_shapes)
        rotation = random_rotation(rng)
        keypoints = (np.tensordot(coefficients, basis, axes=1) @ rotation.T)[:, :2]
        keypoints += noise * rng.normal(size=keypoints.shape)
        outliers = rng.permutation(num_points)[:int(round(outlier_rate * num_points))]
        keypoints[outliers] = rng.uniform(keypoints.min(0), keypoints.max(0), size=(len(outliers), 2))
        for solver in ((star, sharp) if outlier_rate == 0 else (sharp,)):
            estimate = solver.solve(keypoints)
            print(f'{solver.name:12} {outlier_rate:8.0%} {str(estimate.certificate.certified):>9} '
                  f'{estimate.certificate.relative_gap:9.1e} '
                  f'{rotation_angle_deg(estimate.rotation, rotation):8.3f}° '
                  f'{np.max(np.abs(estimate.coefficients - coefficients)):9.1e} '
                  f'{estimate.solve_time_s:6.2f}s')
    return 0


if __name__ == '__main__':
    sys.exit(main())
