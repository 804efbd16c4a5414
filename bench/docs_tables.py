"""Write the measured tables of the documentation from bench/results/*.json.

Every Markdown file under docs/ (and README.md) may hold blocks

    <!-- table: NAME -->
    ...
    <!-- end table -->

whose content this script replaces with the table NAME rendered from the benchmark results
(RENDERERS below). ``--check`` changes nothing and exits 1 when a committed table differs
from what the results give (the test suite runs it), so a table is never copied by hand.

    PYTHONPATH=. .venv/bin/python bench/docs_tables.py [--check]
"""
from __future__ import annotations

import argparse
import json
import math
import re
import sys
from pathlib import Path

from bench.bench_vs_pnp import TARGET_LABELS

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / 'bench' / 'results'
BLOCK = re.compile(r'(<!-- table: (?P<name>[a-z_]+) -->\n)(?P<body>.*?)(<!-- end table -->)', re.DOTALL)
SETTING_NAMES = {'image': 'outliers in the image', 'bbox': 'outliers in the car\'s box',
                 'demo': "the demo's scene", 'weak': 'weak perspective'}


def _load(name: str) -> dict:
    return json.loads((RESULTS / name).read_text())


def _number(value, digits: int = 2) -> str:
    if value is None or (isinstance(value, float) and not math.isfinite(value)):
        return '-'
    return f'{value:.{digits}f}'


def _percent(value) -> str:
    return '-' if value is None else f'{100 * value:.0f} %'


def vs_pnp_table() -> str:
    """Per setting and outlier rate: the shipped pipeline against solvePnPRansac on the mean car."""
    data = _load('vs_pnp.json')
    lines = [f"{data['views_per_rate']} views per outlier rate, seed {data['seed']}, "
             f"{data['date_utc'][:10]}, commit {data['source']['commit'][:7]}. Rotation error in degrees, "
             'position error in metres (weak perspective: pixels of the image of the model origin), '
             'shape error in metres; "fail": rotation error above 30 degrees; "WARN": published as suspect.',
             '',
             '| setting | outliers | rotation median / p90 | peer | position median | peer | shape median | '
             'mean shape | fail | peer fail | WARN | ms median | peer ms |',
             '|---|---|---|---|---|---|---|---|---|---|---|---|---|']
    for setting, result in data['results'].items():
        for rate, row in result['by_rate'].items():
            ours, peer = row['methods']['pipeline'], row['methods']['pnp_mean']
            warn = ours['levels']['warn'] + ours['levels']['error']
            lines.append(
                f"| {SETTING_NAMES.get(setting, setting)} | {float(rate):.0%} | "
                f"{_number(ours['rotation_deg']['median'])} / {_number(ours['rotation_deg']['p90'], 1)} | "
                f"{_number(peer['rotation_deg']['median'])} / {_number(peer['rotation_deg']['p90'], 1)} | "
                f"{_number(ours['position']['median'])} | {_number(peer['position']['median'])} | "
                f"{_number(ours['shape_error_median'], 3)} | {_number(row['mean_shape_error_median'], 3)} | "
                f"{_percent(ours['catastrophic_rate'])} | {_percent(peer['catastrophic_rate'])} | "
                f"{warn} of {ours['views']} | {_number(ours['time_ms']['median'], 1)} | "
                f"{_number(peer['time_ms']['median'], 1)} |")
    split = data['status_split_all_settings']
    lines += ['', f"Published status over all settings: WARN on {_percent(split['flagged_share_of_catastrophic'])} "
                  f"of the {split['catastrophic']} failures and on {_percent(split['flagged_share_of_good'])} of the "
                  f"{split['good']} good estimates."]
    return '\n'.join(lines) + '\n'


def vs_pnp_targets() -> str:
    """The targets of the comparison, setting by setting, PASS or FAIL as measured."""
    data = _load('vs_pnp.json')
    lines = ['| target | ' + ' | '.join(SETTING_NAMES.get(s, s) for s in data['results']) + ' |',
             '|---|' + '---|' * len(data['results'])]
    names = list(next(iter(data['results'].values()))['targets'])
    for name in names:
        cells = []
        for result in data['results'].values():
            verdict = result['targets'][name]
            cells.append('-' if verdict['pass'] is None else ('pass' if verdict['pass'] else
                                                              f"FAIL ({verdict['detail']})"))
        lines.append(f"| {TARGET_LABELS.get(name, name)} | " + ' | '.join(cells) + ' |')
    return '\n'.join(lines) + '\n'


RENDERERS = {'vs_pnp': vs_pnp_table, 'vs_pnp_targets': vs_pnp_targets}


def documents() -> list:
    return sorted((ROOT / 'docs').glob('*.md')) + [ROOT / 'README.md']


def rewrite(text: str) -> str:
    def replace(match):
        name = match.group('name')
        if name not in RENDERERS:
            raise SystemExit(f'unknown table {name!r}; known: {", ".join(sorted(RENDERERS))}')
        return match.group(1) + RENDERERS[name]() + match.group(4)
    return BLOCK.sub(replace, text)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('--check', action='store_true', help='change nothing; exit 1 when a table is stale')
    args = parser.parse_args(argv)
    stale = []
    for path in documents():
        if not path.exists():
            continue
        text = path.read_text()
        new = rewrite(text)
        if new != text:
            stale.append(path.relative_to(ROOT))
            if not args.check:
                path.write_text(new)
    if stale:
        print(('stale tables in: ' if args.check else 'rewrote tables in: ') + ', '.join(map(str, stale)))
    return 1 if (stale and args.check) else 0


if __name__ == '__main__':
    sys.exit(main())
