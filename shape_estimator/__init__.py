"""shape_estimator: certifiable and outlier-robust 3D pose and shape from 2D keypoints.

The core library (this package, minus node.py and cli/) is pure numpy/scipy/SCS/cvxpy and never
imports rclpy.
"""
from .certificate import Certificate
from .estimate import Estimate
from .gnc import ShapeSharp
from .problem import NormalizedProblem, ProblemError, ShapeProblem
from .shape_star import ShapeStar

__all__ = ['Certificate', 'Estimate', 'NormalizedProblem', 'ProblemError', 'ShapeProblem', 'ShapeSharp', 'ShapeStar']
