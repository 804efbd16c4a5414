"""shape-model: inspect and convert basis model files.

    shape-model info config/models/car.yaml [--json]
    shape-model convert zhou poseDict.mat human17.yaml [--units unitless] [--scale S] [--axes x,y,z]
                              [--include-mean] [--name NAME]
    shape-model convert pca pca.npz model.yaml [--units m] [--scale S] [--axes x,y,z]
    shape-model convert model in.yaml out.npz          (between the two file formats)

Errors (an invalid model, a bad input file) are printed as 'file: field: problem', exit code 2.
"""
from __future__ import annotations

import argparse
import json
import sys

from ..models import (ModelError, format_summary, load_model, model_from_pca_file, model_from_zhou_dictionary,
                      model_summary, save_model)


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog='shape-model', description='Inspect and convert basis model files '
                                     '(.yaml/.yml or .npz; see README.md, "Basis models").')
    commands = parser.add_subparsers(dest='command', required=True)
    info = commands.add_parser('info', help='validate a model file and print its summary')
    info.add_argument('file')
    info.add_argument('--json', action='store_true', help='print the summary as JSON')
    convert = commands.add_parser('convert', help='convert a dictionary or PCA model to a model file')
    convert.add_argument('source', choices=('zhou', 'pca', 'model'),
                         help="zhou: MATLAB dictionary of Zhou et al. (B 3K x N, optional mu, skel); "
                              "pca: mean + principal directions (.npz with mean, components[, stddev, keypoints] "
                              "or .mat with mu and B), each direction becomes +D and -D beside the mean "
                              "(footnote 4); model: a model file in the other format")
    convert.add_argument('input')
    convert.add_argument('output', help='.yaml, .yml or .npz')
    convert.add_argument('--name', help='model name (default: the input file stem)')
    convert.add_argument('--units', default=None, help="units after --scale: m, cm, mm or unitless "
                         "(default: unitless for zhou, m for pca)")
    convert.add_argument('--scale', type=float, default=1.0, help='multiply all coordinates (default 1)')
    convert.add_argument('--axes', default='x,y,z', help="source axis for model x, y, z, signed, e.g. 'z,-x,-y' "
                         "(default x,y,z)")
    convert.add_argument('--include-mean', action='store_true', help='zhou: put the mean mu first as one more shape')
    convert.add_argument('--basis-key', default='B', help='MATLAB variable of the 3K x N basis (default B)')
    convert.add_argument('--mean-key', default='mu', help='MATLAB variable of the 3 x N mean (default mu)')
    return parser


def main(argv=None) -> int:
    args = _parser().parse_args(argv)
    try:
        if args.command == 'info':
            summary = model_summary(load_model(args.file))
            print(json.dumps(summary, indent=2) if args.json else format_summary(summary))
            return 0
        if args.source == 'zhou':
            model = model_from_zhou_dictionary(args.input, name=args.name, units=args.units or 'unitless',
                                               scale=args.scale, axes=args.axes, include_mean=args.include_mean,
                                               basis_key=args.basis_key, mean_key=args.mean_key)
        elif args.source == 'pca':
            model = model_from_pca_file(args.input, name=args.name, units=args.units or 'm', scale=args.scale,
                                        axes=args.axes, basis_key=args.basis_key, mean_key=args.mean_key)
        else:
            changes = [flag for flag, given in (('--name', args.name), ('--units', args.units),
                                                ('--scale', args.scale != 1.0), ('--axes', args.axes != 'x,y,z'),
                                                ('--include-mean', args.include_mean)) if given]
            if changes:
                raise ModelError(args.input, changes[0], 'convert model only changes the file format')
            model = load_model(args.input)
        save_model(model, args.output)
        print(f'wrote {args.output}: {model.name}, K = {model.num_shapes} shapes, N = {model.num_keypoints} '
              f'keypoints, units {model.units}')
        return 0
    except (ModelError, OSError) as error:
        print(f'shape-model: {error}', file=sys.stderr)
        return 2


if __name__ == '__main__':
    sys.exit(main())
