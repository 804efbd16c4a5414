"""Run every benchmark under bench/ in turn (``make bench``); each prints its table and writes
its JSON (and plots) to bench/results/. Pass --quick for the short versions."""
from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parent


def main() -> int:
    extra = sys.argv[1:]
    failures = []
    for script in sorted(HERE.glob('bench_*.py')):
        print(f'\n=== {script.name} ===', flush=True)
        result = subprocess.run([sys.executable, str(script), *extra], cwd=HERE.parent,
                                env={**os.environ, 'PYTHONPATH': str(HERE.parent)})
        if result.returncode != 0:
            failures.append(script.name)
    if failures:
        print('benchmarks that failed to run: ' + ', '.join(failures))
    return 1 if failures else 0


if __name__ == '__main__':
    sys.exit(main())
