"""shape-estimate: solve one problem given as JSON.

    shape-estimate --input problem.json [--solver NAME] [--noise-bound PX] [--output result.json]

Problem JSON: {"keypoints": N x 2, "basis": K x N x 3, "weights": N (optional),
"alpha": number (optional), "sx": number, "sy": number (optional)}.
Result JSON: rotation, translation, coefficients, objective, certificate {certified,
lower_bound, relative_gap, eig_ratio, ...}, solve_time_s, solver (and inliers, weights,
iterations for robust solvers). Bad input: exit status 2 and a one-line error naming the field.
"""
from __future__ import annotations

import argparse
import sys

from ..problem import ProblemError
from ..solvers import ROBUST_SOLVERS, SDP_CERTIFIED_SOLVERS, SOLVERS, make_solver
from .common import InputError, read_json, run, write_json


def parse_args(argv):
    parser = argparse.ArgumentParser(prog='shape-estimate', description=__doc__.split('\n\n')[0])
    parser.add_argument('--input', required=True, help="problem JSON file ('-' for stdin)")
    parser.add_argument('--solver', default='shape_star', choices=sorted(SOLVERS))
    parser.add_argument('--noise-bound', type=float, default=None,
                        help='largest inlier residual in pixels (robust solvers; required for shape_sharp)')
    parser.add_argument('--gap-tolerance', type=float, default=None,
                        help='largest relative gap that counts as certified (Shape*, Shape#)')
    parser.add_argument('--output', default=None, help='result JSON file (default: stdout)')
    return parser.parse_args(argv)


def solver_options(args, data) -> dict:
    options = {}
    for key in ('alpha', 'sx', 'sy'):
        if key in data:
            value = data[key]
            if not isinstance(value, (int, float)) or isinstance(value, bool):
                raise ProblemError(key, f'must be a number, got {value!r}')
            options[key] = float(value)
    if args.solver in ROBUST_SOLVERS:
        if args.noise_bound is None:
            if args.solver == 'shape_sharp':
                raise ProblemError('noise_bound', '--noise-bound PX is required for shape_sharp')
        else:
            options['noise_bound'] = args.noise_bound
    if args.gap_tolerance is not None and args.solver in SDP_CERTIFIED_SOLVERS:
        options['gap_tolerance'] = args.gap_tolerance
    return options


def main_unchecked(argv=None) -> int:
    args = parse_args(argv)
    data = read_json(args.input)
    for key in ('keypoints', 'basis'):
        if key not in data:
            raise InputError(f'{key}: missing from {args.input}')
    solver = make_solver(args.solver, data['basis'], **solver_options(args, data))
    estimate = solver.solve(data['keypoints'], data.get('weights'))
    write_json(estimate.to_dict(), args.output)
    return 0


def main(argv=None) -> int:
    return run(main_unchecked, argv)


if __name__ == '__main__':
    sys.exit(main())
