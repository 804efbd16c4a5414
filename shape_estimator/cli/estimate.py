"""shape-estimate: solve one problem given as JSON.

    shape-estimate --input problem.json [--solver NAME] [--noise-bound PX] [--output result.json]
                   [--gap-tolerance G] [--certify-time-limit-s S] [--certify-evaluations N]
                   [--sdp-fallback | --no-sdp-fallback] [--camera orthographic|affine]
                   [--shape-prior W] [--fx PX --fy PX --cx PX --cy PX]

Problem JSON: {"keypoints": N x 2, "basis": K x N x 3, "weights": N (optional),
"alpha": number (optional), "sx": number, "sy": number (optional)}.
Result JSON: rotation, translation, coefficients, objective, certificate {certified,
lower_bound, relative_gap, eig_ratio, ...}, solve_time_s, solver (and inliers, weights,
iterations for robust solvers). Through a camera (shape_sharp with --shape-prior or
intrinsics): the published pose (rotation, position, metric), coefficients summing to 1, scale,
translation, suspect, the certificate and inliers, and "weak", the estimate's weak-perspective
form on the corrected inliers. Bad input: exit status 2 and a one-line error naming the field.

Options that are also parameters of the node (shape_estimator.node.PARAMETERS) have the same
name and meaning; the defaults are the library's (the node ships with certify_time_limit_s 1,
certify_evaluations 0 and no SDP fallback, for bounded latency).
"""
from __future__ import annotations

import argparse
import sys

from ..camera import Intrinsics
from ..perspective import CameraShapeSharp
from ..pipeline import PipelineConfig
from ..problem import ProblemError
from ..solvers import BNB_SOLVERS, SDP_CERTIFIED_SOLVERS, SOLVERS, make_solver
from .common import InputError, read_json, run, write_json

CAMERAS = ('orthographic', 'affine')
# Solvers that need an inlier threshold (bnb_l1 accepts one and needs none).
NOISE_BOUND_REQUIRED = frozenset({'shape_sharp', 'robust_altern'})
INTRINSICS = ('fx', 'fy', 'cx', 'cy')
# Options that mean something for some solvers only: given for another, they are refused
# rather than ignored.
APPLIES_TO = {
    'certify_evaluations': SDP_CERTIFIED_SOLVERS,
    'sdp_fallback': SDP_CERTIFIED_SOLVERS,
    'camera': BNB_SOLVERS,
    'shape_prior': frozenset({'shape_sharp'}),
    **{name: frozenset({'shape_sharp'}) for name in INTRINSICS},
}


def make_parser() -> argparse.ArgumentParser:
    defaults = PipelineConfig
    parser = argparse.ArgumentParser(
        prog='shape-estimate', description=__doc__.split('\n\n')[0],
        epilog='Options shared with the node keep its parameter names (dashes for underscores).')
    parser.add_argument('--input', required=True, help="problem JSON file ('-' for stdin)")
    parser.add_argument('--output', default=None, help='result JSON file (default: stdout)')
    parser.add_argument('--solver', default='shape_star', choices=sorted(SOLVERS),
                        help='default: %(default)s')
    parser.add_argument('--noise-bound', type=float, default=None, metavar='PX',
                        help='largest inlier residual in pixels (cbar of eq. (27)); required for shape_sharp '
                             'and robust_altern, ignored by bnb_l1 (default: none)')
    certificate = parser.add_argument_group('certificate (shape_star, shape_sharp; bnb_l1, bnb_l2 where said)')
    certificate.add_argument('--gap-tolerance', type=float, default=defaults.gap_tolerance, metavar='G',
                             help='largest relative gap, eq. (24), that counts as certified; the epsilon of '
                                  'bnb_l1, bnb_l2 (default: %(default)g)')
    certificate.add_argument('--certify-time-limit-s', type=float, default=defaults.certify_time_limit_s,
                             metavar='S',
                             help='time budget of each SDP solve (SCS) and of the certificate search; of the '
                                  'whole search for bnb_l1, bnb_l2. 0 = none (bnb: its own 10 s) '
                                  '(default: %(default)g)')
    certificate.add_argument('--certify-evaluations', type=int, default=None, metavar='N',
                             help='spectra of the dual certificate search started from the trivial certificate, '
                                  'used for nearly collinear bases (the shipped car and human models); 0: such '
                                  f'bases are not searched (default: {defaults.certify_evaluations})')
    certificate.add_argument('--sdp-fallback', action=argparse.BooleanOptionalAction, default=None,
                             help='solve the SDP (SCS) when the dual certificate search does not certify; '
                                  '--no-sdp-fallback returns the estimate uncertified instead, with the '
                                  f"search's valid bound (default: {str(defaults.sdp_fallback).lower()})")
    bnb = parser.add_argument_group('branch and bound (bnb_l1, bnb_l2)')
    bnb.add_argument('--camera', choices=CAMERAS, default=None,
                     help='camera model: orthographic (rows s R, the weak-perspective problem Shape* solves) '
                          'or affine (any two affine rows, the general camera of Chandraker & Kriegman) '
                          '(default: orthographic)')
    camera = parser.add_argument_group(
        'Shape# through a camera, as the node solves it (shape_sharp)',
        'Giving --shape-prior or intrinsics solves with shape_estimator.perspective.CameraShapeSharp: an '
        'exemplar model (sum c = 1), pinhole with --fx --fy --cx --cy, else weak perspective. Without '
        'them shape_sharp is Shape# (Algorithm 1) on eq. (11) as given.')
    camera.add_argument('--shape-prior', type=float, default=None, metavar='W',
                        help='weight of the prior toward the mean shape (1: the spread of coefficients drawn '
                             f'uniformly on the simplex; 0: none) (default: {defaults.shape_prior:g} through a '
                             'camera)')
    for name in ('fx', 'fy'):
        camera.add_argument(f'--{name}', type=float, default=None, metavar='PX',
                            help='focal length, pixels (default: none, weak perspective)')
    for name in ('cx', 'cy'):
        camera.add_argument(f'--{name}', type=float, default=None, metavar='PX',
                            help='principal point, pixels (default: 0)')
    return parser


def parse_args(argv):
    return make_parser().parse_args(argv)


def through_camera(args) -> bool:
    return args.solver == 'shape_sharp' and any(
        getattr(args, name) is not None for name in ('shape_prior', *INTRINSICS))


def _number(data: dict, key: str):
    value = data.get(key)
    if value is None:
        return None
    if not isinstance(value, (int, float)) or isinstance(value, bool):
        raise ProblemError(key, f'must be a number, got {value!r}')
    return float(value)


def _intrinsics(args) -> Intrinsics | None:
    if args.fx is None and args.fy is None:
        if args.cx is not None or args.cy is not None:
            raise ProblemError('fx', '--cx, --cy need --fx and --fy')
        return None
    if args.fx is None or args.fy is None:
        raise ProblemError('fx' if args.fx is None else 'fy', 'give both --fx and --fy')
    return Intrinsics(args.fx, args.fy, args.cx or 0.0, args.cy or 0.0)


def config_from(args, data) -> PipelineConfig:
    """The node's settings (shape_estimator.pipeline.PipelineConfig) for this command line and
    problem: the same names map to the same solver arguments."""
    for name, solvers in APPLIES_TO.items():
        if getattr(args, name) is not None and args.solver not in solvers:
            raise ProblemError(name, f'--{name.replace("_", "-")} applies to {", ".join(sorted(solvers))}, '
                                     f'not {args.solver}')
    if args.noise_bound is None and args.solver in NOISE_BOUND_REQUIRED:
        raise ProblemError('noise_bound', f'--noise-bound PX is required for {args.solver}')
    camera = through_camera(args)
    options = {}
    for key in ('sx', 'sy'):
        value = _number(data, key)
        if value is not None:
            if camera:
                raise ProblemError(key, 'through a camera the intrinsics set the scales; remove it')
            options[key] = value
    if args.solver in BNB_SOLVERS:
        options['orthographic'] = (args.camera or 'orthographic') == 'orthographic'
    alpha = _number(data, 'alpha')
    settings = dict(
        solver=args.solver, alpha=0.0 if alpha is None else alpha, gap_tolerance=args.gap_tolerance,
        certify_time_limit_s=args.certify_time_limit_s, intrinsics=_intrinsics(args),
        solver_options=tuple(options.items()))
    for name in ('noise_bound', 'certify_evaluations', 'sdp_fallback', 'shape_prior'):
        if getattr(args, name) is not None:
            settings[name] = getattr(args, name)
    return PipelineConfig(**settings).validate()


def build_solver(args, data):
    arguments = config_from(args, data).solver_arguments()
    if through_camera(args):
        return CameraShapeSharp(data['basis'], **arguments)
    if args.solver == 'shape_sharp':
        # Shape# on eq. (11) as given: no camera, so none of the camera's settings.
        del arguments['intrinsics'], arguments['shape_prior']
    return make_solver(args.solver, data['basis'], **arguments)


def camera_result(found) -> dict:
    """A CameraShapeSharp estimate as JSON: the published pose and shape, the certificate of its
    weak-perspective form and that form itself (``weak``, eq. (11) on the corrected inliers)."""
    weak = found.weak.to_dict()
    return {
        'rotation': found.rotation.tolist(),
        'position': found.position.tolist(),
        'metric': bool(found.metric),
        'coefficients': found.coefficients.tolist(),
        'scale': float(found.scale),
        'translation': found.translation.tolist(),
        'certificate': weak['certificate'],
        'inliers': weak['inliers'],
        'suspect': found.suspect,
        'source': found.source,
        'reprojection_rms_px': float(found.reprojection_rms_px),
        'solve_time_s': weak['solve_time_s'],
        'solver': CameraShapeSharp.name,
        'weak': weak,
    }


def main_unchecked(argv=None) -> int:
    args = parse_args(argv)
    data = read_json(args.input)
    for key in ('keypoints', 'basis'):
        if key not in data:
            raise InputError(f'{key}: missing from {args.input}')
    solver = build_solver(args, data)
    found = solver.solve(data['keypoints'], data.get('weights'))
    write_json(camera_result(found) if isinstance(solver, CameraShapeSharp) else found.to_dict(), args.output)
    return 0


def main(argv=None) -> int:
    return run(main_unchecked, argv)


if __name__ == '__main__':
    sys.exit(main())
