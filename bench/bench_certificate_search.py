"""Issue 8: other searches for the dual certificate of the shipped car model, against the one
Shape* uses (L-BFGS on the squared negative part of the face spectra, dual_certificate.py).

The car's candidates are the hard case of "Certifying a candidate" (README): a nearly
collinear basis and a residual of 1e-4 of the data's scale. Every search here works on the same
affine set (CandidateCertifier.face: A^T d = -q and complementary slackness) from the same
start (the trivial certificate projected onto it), stops as soon as the negative eigenvalues,
charged as relaxation.valid_lower_bound charges them, are within half the gap tolerance (what
Shape* asks), and is judged by valid_lower_bound of its last point (relative gap <= 1e-3):

- lbfgs: the shipped search (CandidateCertifier.certify).
- lbfgs, own-projection start: the same from the Gram matrix of the fit to the candidate's own
  projection (that start annihilates m2(x*) exactly and is PSD; the data differ by the residual).
- douglas_rachford: Douglas-Rachford splitting between the affine set and the product of the
  face-restricted PSD cones (finite convergence when the intersection has an interior point,
  Bauschke et al. 2016); two spectra per iteration.
- gauss_newton_cg: semismooth Gauss-Newton on the same penalty, the Newton system solved by
  conjugate gradients with the generalized Hessian of the projection onto the negative
  semidefinite cone (divided differences of min(lambda, 0)), Armijo steps.

Problems: the Shape* car views of bench_camera_rate (1 px, seed 807) and the final problems of
Shape# on its car scenes (30 % outliers, seed 808), the candidates Shape* itself certifies.

    PYTHONPATH=. .venv/bin/python bench/bench_certificate_search.py [--quick] [--budget SPECTRA]

Writes bench/results/certificate_search.json. About 4 minutes (--quick: 4 problems of each).
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from bench.bench_camera_rate import car_problems  # noqa: E402
from bench.common import RESULTS_DIR, format_table, machine_info, median, write_json  # noqa: E402
from shape_estimator import ShapeProblem, ShapeSharp, ShapeStar  # noqa: E402
from shape_estimator.certificate import relative_gap  # noqa: E402
from shape_estimator.models import load_model  # noqa: E402
from shape_estimator.resources import resolve_share_path  # noqa: E402
from shape_estimator.synth import SceneConfig, generate_scene  # noqa: E402

CG_ITERATIONS = 30
GAP_TOLERANCE = 1e-3   # Shape*'s default gap_tolerance


def recorded_candidates(solver: ShapeStar, run) -> list[dict]:
    """The (q, coefficients, rotation, start, target gap, normalized problem) of every
    certificate search ``run()`` makes through ``solver``."""
    records, last_problem = [], {}
    certifier, relaxation = solver.certifier, solver.relaxation
    certify, gram = certifier.certify, relaxation.objective_gram_dual

    def gram_recorder(normalized):
        last_problem['normalized'] = normalized
        return gram(normalized)

    def certify_recorder(q, coefficients, rotation, **options):
        records.append(dict(q=q, coefficients=np.array(coefficients), rotation=np.array(rotation),
                            start=options.get('start'), target=options.get('target_gap'),
                            normalized=last_problem.get('normalized')))
        return certify(q, coefficients, rotation, **options)

    certifier.certify, relaxation.objective_gram_dual = certify_recorder, gram_recorder
    try:
        run()
    finally:
        certifier.certify, relaxation.objective_gram_dual = certify, gram
    return [r for r in records if r['start'] is not None]


def own_projection_start(relaxation, record) -> np.ndarray:
    """The trivial certificate of the data replaced by the candidate's own projection."""
    normalized = record['normalized']
    shape = np.tensordot(record['coefficients'], normalized.basis, axes=1)
    projected = shape @ (normalized.projection @ record['rotation']).T

    class OwnFit:   # the fields objective_gram_dual reads
        keypoints, basis, weights = projected, normalized.basis, normalized.weights
        projection, alpha = normalized.projection, normalized.alpha
    return relaxation.objective_gram_dual(OwnFit)


class FaceBlocks:
    """The blocks of a dual vector restricted to a candidate's face, and the way back."""

    def __init__(self, certifier, face):
        self.certifier, self.face = certifier, face
        self.relaxation = certifier.relaxation

    def split(self, d):
        c = self.certifier
        moment = c._moment.unpack(d[c._moment.start:c._moment.stop][None])[0]
        localizing = c._localizing.unpack(d[c._localizing_start:c._localizing_stop].reshape(c._localizing_count, -1))
        W, V = self.face.moment_face, self.face.localizing_face
        constrained = self.face.constrained
        return [(W.T @ moment @ W)[None], V.T[None] @ localizing[constrained] @ V[None], localizing[~constrained]]

    def merge(self, d, blocks):
        """d with its face blocks replaced (the parts outside the faces kept)."""
        c, out = self.certifier, d.copy()
        W, V = self.face.moment_face, self.face.localizing_face
        constrained = self.face.constrained
        moment = c._moment.unpack(d[c._moment.start:c._moment.stop][None])[0]
        keep = moment - W @ (W.T @ moment @ W) @ W.T
        out[c._moment.start:c._moment.stop] = c._moment.pack((keep + W @ blocks[0][0] @ W.T)[None])[0]
        localizing = c._localizing.unpack(d[c._localizing_start:c._localizing_stop].reshape(c._localizing_count, -1))
        restricted = V[None] @ (V.T[None] @ localizing[constrained] @ V[None]) @ V.T[None]
        localizing[constrained] += V[None] @ blocks[1] @ V.T[None] - restricted
        localizing[~constrained] = blocks[2]
        out[c._localizing_start:c._localizing_stop] = c._localizing.pack(localizing).ravel()
        return out

    def lift(self, blocks):
        """The dual vector whose face blocks are ``blocks`` and which is zero elsewhere."""
        return self.merge(np.zeros(self.certifier.num_duals), blocks)

    def charge(self, blocks) -> float:
        """What the negative eigenvalues cost the bound (as valid_lower_bound charges them)."""
        return self.charge_of_spectra([np.linalg.eigvalsh(b) for b in blocks])

    def charge_of_spectra(self, spectra) -> float:
        bounds = (self.relaxation.moment_trace_bound, self.relaxation.localizing_trace_bound,
                  self.relaxation.localizing_trace_bound)
        return sum(float(np.sum(np.maximum(-lam[:, 0], 0.0))) * t for lam, t in zip(spectra, bounds) if len(lam))


def douglas_rachford(certifier, face, target, budget):
    blocks = FaceBlocks(certifier, face)
    x = affine = face.point
    spectra = 0
    while spectra + 2 <= budget:
        spectra += 1
        if blocks.charge(blocks.split(affine)) <= target * face.scale:
            break
        spectra += 1
        cone = blocks.merge(x, [_psd_part(b) for b in blocks.split(x)])
        affine = face.point + face.project(2.0 * cone - x - face.point)
        x = x + affine - cone
    return affine, spectra, 0


def gauss_newton_cg(certifier, face, target, budget):
    blocks = FaceBlocks(certifier, face)
    d, spectra, products = face.point, 0, 0

    def analyse(d):
        values, vectors, negative, weights = [], [], [], []
        for block in blocks.split(d):
            lam, Q = np.linalg.eigh(block)
            low = np.minimum(lam, 0.0)
            difference = lam[:, :, None] - lam[:, None, :]
            with np.errstate(divide='ignore', invalid='ignore'):
                divided = (low[:, :, None] - low[:, None, :]) / difference
            same = np.abs(difference) <= 1e-14
            divided[same] = np.broadcast_to((lam < 0)[:, :, None], divided.shape)[same]
            values.append(lam)
            vectors.append(Q)
            negative.append((Q * low[:, None, :]) @ np.swapaxes(Q, 1, 2))
            weights.append(divided)
        value = 0.5 * sum(float(np.sum(np.minimum(v, 0.0) ** 2)) for v in values)
        return value, blocks.charge_of_spectra(values), vectors, negative, weights

    value, charge, vectors, negative, weights = analyse(d)
    spectra += 1
    while charge > target * face.scale and spectra < budget:
        gradient = face.project(blocks.lift(negative))

        def hessian(v):
            parts = []
            for Q, W, block in zip(vectors, weights, blocks.split(v)):
                rotated = np.swapaxes(Q, 1, 2) @ block @ Q
                parts.append(Q @ (W * rotated) @ np.swapaxes(Q, 1, 2))
            return face.project(blocks.lift(parts)) + 1e-8 * v

        step, residual = np.zeros_like(d), -gradient
        direction, squared = residual.copy(), residual @ residual
        for _ in range(CG_ITERATIONS):
            products += 1
            curvature = hessian(direction)
            length = squared / (direction @ curvature)
            step += length * direction
            residual -= length * curvature
            new_squared = residual @ residual
            if new_squared <= 1e-6 * (gradient @ gradient):
                break
            direction = residual + (new_squared / squared) * direction
            squared = new_squared
        slope, length = gradient @ step, 1.0
        while spectra < budget:
            spectra += 1
            trial = analyse(d + length * step)
            if trial[0] <= value + 1e-4 * length * slope or length < 1e-3:
                break
            length *= 0.5
        d = d + length * step
        value, charge, vectors, negative, weights = trial
    return d, spectra, products


def _psd_part(stack):
    lam, Q = np.linalg.eigh(stack)
    return (Q * np.maximum(lam, 0.0)[:, None, :]) @ np.swapaxes(Q, 1, 2)


def run_search(name, certifier, record, budget):
    relaxation = certifier.relaxation
    q, coefficients, rotation = record['q'], record['coefficients'], record['rotation']
    tic = time.perf_counter()
    products = 0
    if name.startswith('lbfgs'):
        start = record['start'] if name == 'lbfgs' else own_projection_start(relaxation, record)
        found = certifier.certify(q, coefficients, rotation, max_evaluations=budget, start=start,
                                  target_gap=record['target'], stall_check=False)
        dual, spectra, objective = found.dual, found.evaluations, found.objective
    else:
        face = certifier.face(q, coefficients, rotation, record['start'])
        search = douglas_rachford if name == 'douglas_rachford' else gauss_newton_cg
        dual, spectra, products = search(certifier, face, record['target'], budget)
        objective = face.objective
    seconds = time.perf_counter() - tic
    # judged as Shape* judges its estimates: eq. (24) with the floor of certificate.relative_gap
    gap = relative_gap(objective, relaxation.valid_lower_bound(q, dual), float(q[0]))
    return dict(spectra=spectra, hessian_products=products, seconds=seconds, relative_gap=float(gap),
                certified=bool(gap <= GAP_TOLERANCE))


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split('\n\n')[0])
    parser.add_argument('--quick', action='store_true', help='4 problems of each kind')
    parser.add_argument('--budget', type=int, default=300, help='spectra per search (default 300)')
    args = parser.parse_args(argv)
    count = 4 if args.quick else 12
    model = load_model(resolve_share_path('config/models/car.yaml'))
    rng = np.random.default_rng(807)
    config = SceneConfig(camera='weak', rotation='road', noise_px=1.0)
    views = [ShapeProblem.create(s.keypoints, model.shapes, s.weights)
             for s in (generate_scene(model, config, rng) for _ in range(count + 1))][1:]
    star = ShapeStar(model.shapes, sdp_fallback=False, certify_evaluations=1)
    records = {'Shape* car views, 1 px': recorded_candidates(star, lambda: [star.solve_problem(p) for p in views])}
    basis, scenes = car_problems(count)
    sharp = ShapeSharp(basis, noise_bound=5.0, sdp_fallback=False, certify_evaluations=1)
    records['Shape# final car problems, 30 % outliers'] = recorded_candidates(
        sharp.certifier, lambda: [sharp.solve_problem(p) for p in scenes[1:]])
    certifier = star.certifier
    names = ('lbfgs', 'lbfgs, own-projection start', 'douglas_rachford', 'gauss_newton_cg')
    report = {'machine': machine_info(), 'budget_spectra': args.budget, 'cg_iterations': CG_ITERATIONS,
              'results': {}}
    table = []
    for kind, problems in records.items():
        report['results'][kind] = {}
        for name in names:
            rows = [run_search(name, certifier, record, args.budget) for record in problems]
            summary = dict(problems=len(rows), certified=sum(r['certified'] for r in rows),
                           median_spectra=median([r['spectra'] for r in rows]),
                           median_seconds=median([r['seconds'] for r in rows]),
                           median_relative_gap=median([r['relative_gap'] for r in rows]), runs=rows)
            report['results'][kind][name] = summary
            table.append([kind, name, f"{summary['certified']}/{summary['problems']}",
                          f"{summary['median_spectra']:.0f}", f"{summary['median_seconds']:.2f}",
                          f"{summary['median_relative_gap']:.1e}"])
            print(f'{kind}: {name} done', flush=True)
    print(format_table(['problems', 'search', 'certified', 'spectra (median)', 's (median)', 'gap (median)'], table))
    name = 'certificate_search_quick.json' if args.quick else 'certificate_search.json'
    path = write_json(RESULTS_DIR / name, report)
    print(f'wrote {path}')
    return 0


if __name__ == '__main__':
    sys.exit(main())
