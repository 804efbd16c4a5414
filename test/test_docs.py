"""The documentation: a short README for a user, one page per subject in docs/ for the rest.

- Every section of the README as it was before it was split into docs/ still has a place: the
  headings are frozen below from ``git show 31bb459:README.md`` (the commit the split started
  from), each with the page and the phrase (a heading line, or text) where its subject now is.
- No product page (README.md, docs/*.md) names an issue number: users have no issues to look up.
- The README stays short and shows the two commands; relative links between the pages resolve,
  anchors included.
- The modules of shape_estimator/ import each other without a circle (module-level imports).
"""
import ast
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SPLIT_FROM = '31bb459'          # the commit whose README.md was split into docs/
# Each line: a heading of the old README  =>  the page where its subject is now  =>  the phrase
# there (a phrase starting with '#' must be a heading of that page, any other must occur in its text).
MOVED = [tuple(part.strip() for part in line.split('  =>  ')) for line in r"""
# shape_estimator  =>  README.md  =>  # shape_estimator
## Two commands  =>  README.md  =>  ## Two commands
## Status and known limits  =>  README.md  =>  ## Known limits
### What "certified" means  =>  docs/certificate.md  =>  ## What "certified" means
## Command line  =>  docs/cli.md  =>  # Command line
## Shape\*: certifiable shape reconstruction  =>  docs/shape_star.md  =>  # Shape\*: certifiable shape reconstruction
### The certificate  =>  docs/certificate.md  =>  ## The certificate's fields
### Certifying a candidate: the fast path  =>  docs/certificate.md  =>  ## Certifying a candidate: the fast path
### Camera rate (issue 8)  =>  docs/benchmarks.md  =>  ## Camera rate
### Measured: Table 1 on this machine  =>  docs/benchmarks.md  =>  ## Table 1: Shape\* on the Sec. 7.1 protocol
### Tests  =>  docs/design.md  =>  test_shape_star.py
## Shape#: robust estimation with outliers (issue 4)  =>  docs/shape_sharp.md  =>  # Shape#: robust estimation with outliers
### Python  =>  docs/shape_sharp.md  =>  from shape_estimator import ShapeSharp
### Command line  =>  docs/cli.md  =>  --solver shape_sharp
### Baselines  =>  docs/shape_sharp.md  =>  ## Baselines
### Benchmark (Fig. 2 of the paper)  =>  docs/benchmarks.md  =>  ## Fig. 2: Shape# against the local baselines
### Tests  =>  docs/design.md  =>  test_gnc.py
## Bilinear branch and bound (Chandraker & Kriegman 2008)  =>  docs/bilinear.md  =>  # The bilinear branch and bound
## Basis models  =>  docs/models.md  =>  # Models and the scene generator
### File format  =>  docs/models.md  =>  ## File format
### Shipped models  =>  docs/models.md  =>  ## Shipped models
### Converters: `shape-model convert`  =>  docs/models.md  =>  ## Converters: `shape-model convert`
### Synthetic scenes: `shape-synth`  =>  docs/models.md  =>  ## Synthetic scenes: `shape-synth`
## The ROS 2 node  =>  docs/node.md  =>  # The ROS 2 node
### Running  =>  docs/node.md  =>  ## Running
### Topics  =>  docs/node.md  =>  ## Topics and QoS
### Input message layouts  =>  docs/node.md  =>  ## Input message layouts
### Outputs  =>  docs/node.md  =>  ## Outputs
### Typed output  =>  docs/node.md  =>  ## Typed output
### Online behaviour  =>  docs/node.md  =>  ## Online behaviour
### Parameters  =>  docs/node.md  =>  ## Parameters
## Bags, evaluation and the demo (issue 6)  =>  docs/bags.md  =>  # Bags, evaluation and the demo
### The demo: `make demo`  =>  docs/bags.md  =>  ## The demo: `make demo`
### `shape-bag`: synthesize, play, record, inspect  =>  docs/bags.md  =>  ## `shape-bag`: synthesize, play, record, inspect
### `shape-eval`: accuracy, certificates and latency from a bag  =>  docs/bags.md  =>  ## `shape-eval`: accuracy, certificates and latency from a bag
### Tests  =>  docs/design.md  =>  test_replay.py
## Layout  =>  docs/design.md  =>  ## Module map
""".strip().splitlines()]
ISSUE_NUMBER = re.compile(r'\bissues?\s*#?\s*[0-9]+', re.IGNORECASE)
LINK = re.compile(r'\[[^\]]*\]\(([^)\s]+)\)')
README_MAX_LINES = 300


def product_pages() -> list:
    return [ROOT / 'README.md'] + sorted((ROOT / 'docs').glob('*.md'))


def lines_outside_code(text: str) -> list:
    lines, fenced = [], False
    for line in text.splitlines():
        if line.lstrip().startswith('```'):
            fenced = not fenced
        elif not fenced:
            lines.append(line)
    return lines


def headings(text: str) -> list:
    return [line.rstrip() for line in lines_outside_code(text) if re.match(r'#{1,6} ', line)]


def anchor(heading: str) -> str:
    """GitHub's anchor of a heading line: lower case, punctuation dropped, spaces to hyphens."""
    title = heading.lstrip('#').strip().lower()
    return re.sub(r'[^\w\- ]', '', title).replace(' ', '-')


# ---------------------------------------------------------------- every old section has a place
def test_the_frozen_headings_are_the_old_readme_s():
    try:
        old = subprocess.run(['git', 'show', f'{SPLIT_FROM}:README.md'], cwd=ROOT, capture_output=True,
                             text=True, check=True).stdout
    except (OSError, subprocess.CalledProcessError):
        pytest.skip(f'the history holds no commit {SPLIT_FROM} (a shallow clone, or no git)')
    assert headings(old) == [heading for heading, _, _ in MOVED]


@pytest.mark.parametrize('old, page, phrase', MOVED, ids=[f'{i}:{m[0]}' for i, m in enumerate(MOVED)])
def test_every_section_of_the_old_readme_has_a_place(old, page, phrase):
    text = (ROOT / page).read_text()
    if phrase.startswith('#'):
        assert phrase in headings(text), f'{old!r}: {page} has no heading {phrase!r}'
    else:
        assert phrase in text, f'{old!r}: {page} does not mention {phrase!r}'


# ---------------------------------------------------------------- product text
def test_no_product_page_names_an_issue_number():
    found = [f'{page.relative_to(ROOT)}:{number}: {line.strip()}'
             for page in product_pages()
             for number, line in enumerate(page.read_text().splitlines(), 1) if ISSUE_NUMBER.search(line)]
    assert not found, '\n'.join(found)


def test_the_readme_is_short_and_shows_the_two_commands():
    text = (ROOT / 'README.md').read_text()
    assert len(text.splitlines()) <= README_MAX_LINES
    assert 'make demo' in text and 'make test' in text


def test_relative_links_resolve_to_pages_and_their_headings():
    broken = []
    for page in product_pages():
        for target in LINK.findall('\n'.join(lines_outside_code(page.read_text()))):
            if re.match(r'[a-z]+:', target):          # http:, https:, mailto:
                continue
            path, _, fragment = target.partition('#')
            linked = (page.parent / path).resolve() if path else page
            if not linked.exists():
                broken.append(f'{page.relative_to(ROOT)}: {target} (no such file)')
            elif fragment and linked.suffix == '.md' and fragment not in {anchor(h) for h in headings(linked.read_text())}:
                broken.append(f'{page.relative_to(ROOT)}: {target} (no such heading)')
    assert not broken, '\n'.join(broken)


# ---------------------------------------------------------------- the module graph
def module_imports(package: Path) -> dict:
    """{module: modules of the package it imports when it is imported}. Only imports that run at
    import time count: those at module level, also inside module-level if/try/with blocks and class
    bodies; an import inside a function runs when the function is called (the solver registry
    imports each solver so, and perspective reaches gnc so), and cannot make an import circle.
    Importing a submodule also runs its parent packages' __init__; those implicit edges are left
    out (a package that imports its own submodules would otherwise always be a circle)."""
    root = package.parent
    modules = {}
    for path in package.rglob('*.py'):
        parts = list(path.relative_to(root).with_suffix('').parts)
        if parts[-1] == '__init__':
            parts = parts[:-1]
        modules['.'.join(parts)] = path

    def imported_at_import_time(node):
        for child in ast.iter_child_nodes(node):
            if isinstance(child, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
                continue
            if isinstance(child, (ast.Import, ast.ImportFrom)):
                yield child
            yield from imported_at_import_time(child)

    graph = {}
    for name, path in modules.items():
        package_name = name if path.name == '__init__.py' else name.rpartition('.')[0]
        edges = set()
        for node in imported_at_import_time(ast.parse(path.read_text())):
            if isinstance(node, ast.Import):
                edges |= {alias.name for alias in node.names if alias.name in modules}
                continue
            if node.level:
                base = package_name.split('.')[:len(package_name.split('.')) - (node.level - 1)]
                source = '.'.join(base + ([node.module] if node.module else []))
            else:
                source = node.module or ''
            for alias in node.names:
                submodule = f'{source}.{alias.name}'
                edges.add(submodule if submodule in modules else source)
        graph[name] = {edge for edge in edges if edge in modules and edge != name}
    return graph


def find_cycle(graph: dict) -> list:
    """One import circle as a list of modules (first == last), or []."""
    state, stack = {}, []

    def visit(module):
        state[module] = 'open'
        stack.append(module)
        for successor in sorted(graph[module]):
            if state.get(successor) == 'open':
                return stack[stack.index(successor):] + [successor]
            if successor not in state:
                cycle = visit(successor)
                if cycle:
                    return cycle
        stack.pop()
        state[module] = 'done'
        return []

    for module in sorted(graph):
        if module not in state:
            cycle = visit(module)
            if cycle:
                return cycle
    return []


def test_the_module_graph_of_the_package_has_no_circle():
    graph = module_imports(ROOT / 'shape_estimator')
    assert {'shape_estimator.gnc', 'shape_estimator.solvers', 'shape_estimator.pipeline'} <= set(graph)
    assert 'shape_estimator.shape_star' in graph['shape_estimator.gnc']      # the graph sees imports
    cycle = find_cycle(graph)
    assert not cycle, 'import circle: ' + ' -> '.join(cycle)


def test_the_cycle_finder_finds_a_circle():
    assert find_cycle({'a': {'b'}, 'b': {'c'}, 'c': {'a'}}) == ['a', 'b', 'c', 'a']
    assert find_cycle({'a': {'b'}, 'b': set(), 'c': {'a', 'b'}}) == []
