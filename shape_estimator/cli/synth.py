"""shape-synth: a synthetic scene (keypoints with ground truth) from a basis model.

    shape-synth --model config/models/car.yaml --seed 0 --outliers 0.3 --noise-px 1 \
                --camera perspective --output scene.json [--truth truth.json]

The output is the problem JSON of `shape-estimate --input` (keypoints, basis, weights, alpha)
with a "scene" object and the "truth"; with --truth the truth goes to its own file instead
(for blind evaluation). Invalid options or models: a message naming the field, exit code 2.
"""
from __future__ import annotations

import argparse
import json
import sys

from ..models import ModelError, load_model
from ..problem import ProblemError
from ..synth import CAMERAS, COEFFICIENT_DRAWS, OUTLIER_REGIONS, ROTATIONS, SceneConfig, generate_scene


def _image_size(text: str) -> tuple[int, int]:
    try:
        width, height = (int(v) for v in text.lower().split('x'))
    except ValueError:
        raise argparse.ArgumentTypeError(f'expected WIDTHxHEIGHT such as 1280x720, got {text!r}') from None
    return width, height


def _parser() -> argparse.ArgumentParser:
    defaults = SceneConfig()
    parser = argparse.ArgumentParser(prog='shape-synth', description='Generate a synthetic keypoint scene with '
                                     'ground truth from a basis model (see README.md, "Basis models").')
    parser.add_argument('--model', required=True, help='model file (.yaml/.yml/.npz)')
    parser.add_argument('--seed', type=int, default=0, help='random seed (default 0)')
    parser.add_argument('--camera', choices=CAMERAS, default=defaults.camera)
    parser.add_argument('--image-size', type=_image_size, default=(defaults.image_width, defaults.image_height),
                        metavar='WxH', help=f'default {defaults.image_width}x{defaults.image_height}')
    parser.add_argument('--fx', type=float, default=defaults.fx)
    parser.add_argument('--fy', type=float, default=defaults.fy)
    parser.add_argument('--cx', type=float, default=None, help='default: image centre')
    parser.add_argument('--cy', type=float, default=None, help='default: image centre')
    parser.add_argument('--depth', type=float, default=defaults.depth,
                        help=f'distance of the model origin along the optical axis, model units (default {defaults.depth})')
    parser.add_argument('--scale', type=float, default=None,
                        help='weak perspective: pixels per model unit (default fx / depth)')
    parser.add_argument('--rotation', choices=ROTATIONS, default=defaults.rotation)
    parser.add_argument('--coefficients', choices=COEFFICIENT_DRAWS, default=defaults.coefficients)
    parser.add_argument('--active-shapes', type=int, default=0, help='only this many nonzero coefficients (0: all)')
    parser.add_argument('--noise-px', type=float, default=0.0, help='Gaussian pixel noise sigma')
    parser.add_argument('--outliers', type=float, default=0.0, help='fraction of visible keypoints replaced')
    parser.add_argument('--outlier-region', choices=OUTLIER_REGIONS, default=defaults.outlier_region)
    parser.add_argument('--missing', type=float, default=0.0, help='fraction of keypoints missing (weight 0)')
    parser.add_argument('--alpha', type=float, default=0.0, help='lasso weight written into the problem')
    parser.add_argument('--output', default='-', help='scene JSON file (default: standard output)')
    parser.add_argument('--truth', default=None, help='write the truth here instead of into the scene')
    return parser


def _write(data: dict, path: str) -> None:
    text = json.dumps(data)
    if path == '-':
        print(text)
    else:
        with open(path, 'w', encoding='utf-8') as stream:
            stream.write(text + '\n')


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        model = load_model(args.model)
        config = SceneConfig(camera=args.camera, image_width=args.image_size[0], image_height=args.image_size[1],
                             fx=args.fx, fy=args.fy, cx=args.cx, cy=args.cy, depth=args.depth,
                             weak_scale=args.scale, rotation=args.rotation, coefficients=args.coefficients,
                             active_shapes=args.active_shapes, noise_px=args.noise_px, outlier_rate=args.outliers,
                             outlier_region=args.outlier_region, missing_rate=args.missing, alpha=args.alpha)
        scene = generate_scene(model, config, args.seed)
        data = scene.to_json(include_truth=args.truth is None)
        data['scene']['seed'] = args.seed
        _write(data, args.output)
        if args.truth is not None:
            _write(scene.truth.to_dict(), args.truth)
        return 0
    except (ModelError, ProblemError, OSError) as error:
        print(f'shape-synth: {error}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
