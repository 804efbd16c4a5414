"""The initial camera box: bounds on the camera entries that provably contain every camera at
least as good as a known objective value U (so the search's box contains the global optimum).

For a point with objective <= U, image row r satisfies, for any constant c,
    min_t |S(alpha) a_r + t|  <=  |u_r - c|  +  |residual_r|  <=  D_r + R_U
(triangle inequality in the row's weighted L2 norm |z| = sqrt(sum_j omega_jr z_j^2);
D_r = min_c |u_r - c|; R_U = sqrt(U) for L2, and U / sqrt(min omega) for L1, because
sum omega z^2 <= (sum omega |z|)^2 / min omega). Writing a_r = |a_r| v with |v| = 1 and
    h(v) = min over alpha in the simplex and t of |S(alpha) v + t|,
this gives |a_r| <= (D_r + R_U) / h(v), hence |a_rk| <= (D_r + R_U) |v_k| / h(v).

h is bounded below on a grid of directions (cells of the faces x = 1, y = 1, z = 1 of the cube,
radially projected; h(-v) = h(v) covers the other half) by a dual certificate at each cell
centre, minus a Lipschitz term for the rest of the cell:
- h(v)^2 = dist^2(0, conv{X_i v}) >= 2 min_i <x, X_i v> - |x|^2 for any x = S(alpha) v (the
  Frank-Wolfe duality bound, from the convexity of |.|^2; the exemplars are centred with the
  weights, so t = 0), with alpha from accelerated projected gradient on the simplex;
- |h(v) - h(v')| <= L |v - v'| with L = max_i ||X_i|| (weighted operator norm), and a cell of
  side 2/g on the cube face lies within sqrt(2)/g of its centre on the sphere (radial
  projection from outside the unit ball is 1-Lipschitz).
Cells are subdivided while the Lipschitz loss exceeds 3/4 of the centre's bound (so the box is
at most about 4 times what the exact h would give); if some cell's bound stays non-positive
(a flat or degenerate convex combination of exemplars), no box is proven.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from .model import BilinearProblem


@dataclass(frozen=True)
class CameraBox:
    lower: np.ndarray     # (6,) normalized units
    upper: np.ndarray
    proven: bool
    reason: str


def _directions(cells: np.ndarray) -> np.ndarray:
    """cells (K, 3): face (0, 1, 2) and the two face coordinates of the centre -> unit vectors."""
    vectors = np.empty((len(cells), 3))
    for face in range(3):
        chosen = cells[:, 0] == face
        others = [axis for axis in range(3) if axis != face]
        vectors[chosen, face] = 1.0
        vectors[chosen, others[0]] = cells[chosen, 1]
        vectors[chosen, others[1]] = cells[chosen, 2]
    return vectors / np.linalg.norm(vectors, axis=1, keepdims=True)


def _project_simplex(v: np.ndarray) -> np.ndarray:
    """Euclidean projection of each row of ``v`` (K, m) onto the probability simplex."""
    u = -np.sort(-v, axis=1)
    cumulative = np.cumsum(u, axis=1) - 1.0
    index = np.arange(1, v.shape[1] + 1)
    rho = np.count_nonzero(u - cumulative / index > 0, axis=1)          # >= 1
    theta = cumulative[np.arange(len(v)), rho - 1] / rho
    return np.maximum(v - theta[:, None], 0.0)


def _direction_bounds(problem: BilinearProblem, vectors: np.ndarray, omega: np.ndarray,
                      iterations: int = 60) -> np.ndarray:
    """Lower bounds of h(v) (module docstring) in the weighted norm of ``omega`` for every row
    of ``vectors`` (K, 3). For the Gram matrices G = (<X_i v, X_j v>_omega) the points
    x = sum alpha_i X_i v with alpha in the simplex give h(v)^2 >= 2 min_i (G alpha)_i -
    alpha' G alpha (valid for any such alpha); alpha is taken from accelerated projected
    gradient descent on alpha' G alpha over the simplex (all directions at once), keeping the
    best bound met. 60 iterations give the same camera boxes as 200 to 2e-5 on the Sec. 6.1
    target (m = 20, N = 100) in 0.28 s instead of 0.46 s (fewer iterations only loosen the box)."""
    points = np.einsum('ijk,Kk->Kij', problem.exemplars, vectors)        # (K, m, n): X_i v
    gram = np.einsum('Kin,n,Kjn->Kij', points, omega, points)
    K, m, _ = gram.shape
    step = 1.0 / np.maximum(np.linalg.eigvalsh(gram)[:, -1], 1e-300)
    alpha = np.full((K, m), 1.0 / m)
    momentum, previous, t = alpha.copy(), alpha.copy(), 1.0
    best = np.full(K, -np.inf)
    for iteration in range(iterations):
        gradient = np.matmul(gram, momentum[:, :, None])[:, :, 0]
        alpha = _project_simplex(momentum - step[:, None] * gradient)
        t_next = 0.5 * (1.0 + np.sqrt(1.0 + 4.0 * t * t))
        momentum = alpha + ((t - 1.0) / t_next) * (alpha - previous)
        previous, t = alpha, t_next
        if iteration % 20 == 19 or iteration == iterations - 1:
            g_alpha = np.matmul(gram, alpha[:, :, None])[:, :, 0]
            best = np.maximum(best, 2.0 * g_alpha.min(axis=1) - np.einsum('Ki,Ki->K', alpha, g_alpha))
    return np.sqrt(np.maximum(best, 0.0))


def _row_radius(problem: BilinearProblem, row: int, upper: float) -> float:
    """D_r + R_U (module docstring)."""
    omega, u = problem.weights[:, row], problem.image[:, row]
    spread = float(np.sqrt(omega @ (u - omega @ u / omega.sum()) ** 2))
    upper = max(upper, 0.0)
    residual = np.sqrt(upper) if problem.norm == 'l2' else upper / np.sqrt(omega.min())
    return spread + float(residual)


def camera_box(problem: BilinearProblem, upper: float, grid: int = 4, refinements: int = 6,
               max_cells: int = 3000, loss: float = 0.75) -> CameraBox:
    """Bounds |a_rk| <= b_rk holding for every camera of objective <= ``upper`` (module docstring)."""
    # the two rows' weights differ by a constant factor: compute h once, in row 0's norm
    omega = problem.weights[:, 0]
    ratio = float(np.sqrt(np.mean(problem.weights[:, 1] / omega)))
    lipschitz = float(max(np.linalg.norm(np.sqrt(omega)[:, None] * X, ord=2) for X in problem.exemplars))
    side = 2.0 / grid
    centres = (np.arange(grid) + 0.5) * side - 1.0
    f, a, b = np.meshgrid(np.arange(3), centres, centres, indexing='ij')
    cells = np.stack([f.ravel(), a.ravel(), b.ravel()], axis=1).astype(float)
    sides = np.full(len(cells), side)
    extent = np.zeros(3)
    evaluated = 0
    for depth in range(refinements + 1):
        vectors = _directions(cells)
        radius = np.sqrt(2.0) * sides / 2.0
        centre_bound = _direction_bounds(problem, vectors, omega)
        evaluated += len(cells)
        lower = centre_bound - lipschitz * radius
        final = depth == refinements or evaluated + 4 * np.count_nonzero(lower < (1 - loss) * centre_bound) > max_cells
        accept = (lower > 0) if final else (lower > 0) & (lower >= (1 - loss) * centre_bound)
        if np.any(accept):
            reach = (np.abs(vectors[accept]) + radius[accept, None]) / lower[accept, None]
            extent = np.maximum(extent, reach.max(axis=0))
        if np.all(accept):
            break
        if final:
            return CameraBox(-np.full(6, np.inf), np.full(6, np.inf), False,
                             'no data bound on the camera: some convex combination of the exemplars is '
                             '(nearly) flat, so h(v) could not be bounded away from 0')
        bad, half = cells[~accept], sides[~accept] / 2.0
        offsets = np.array([[-1, -1], [-1, 1], [1, -1], [1, 1]]) * (half[:, None, None] / 2.0)
        children = np.repeat(bad[:, None, :], 4, axis=1)
        children[:, :, 1:] += offsets
        cells = children.reshape(-1, 3)
        sides = np.repeat(half, 4)
    bounds = np.concatenate([_row_radius(problem, 0, upper) * extent,
                             _row_radius(problem, 1, upper) * extent / ratio])
    return CameraBox(-bounds, bounds, True, f'camera box from the data ({evaluated} directions)')
