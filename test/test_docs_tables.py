"""The measured tables in docs/ and README.md are written by bench/docs_tables.py from
bench/results/*.json; this fails when a committed table differs from what the results give."""
from bench import docs_tables


def test_committed_tables_match_the_benchmark_results(capsys):
    assert docs_tables.main(['--check']) == 0, capsys.readouterr().out


def test_every_table_block_names_a_known_table():
    names = set()
    for path in docs_tables.documents():
        if path.exists():
            names |= {match.group('name') for match in docs_tables.BLOCK.finditer(path.read_text())}
    assert names <= set(docs_tables.RENDERERS)
    assert {'vs_pnp', 'vs_pnp_targets'} <= names          # the comparison is documented


def test_the_comparison_table_has_a_row_per_setting_and_rate():
    data = docs_tables._load('vs_pnp.json')
    rows = [line for line in docs_tables.vs_pnp_table().splitlines() if line.startswith('| ') and '%' in line]
    assert len(rows) == sum(len(result['by_rate']) for result in data['results'].values())


def test_every_renderer_has_its_table_and_the_readme_its_status():
    used = {}
    for path in docs_tables.documents():
        if path.exists():
            for match in docs_tables.BLOCK.finditer(path.read_text()):
                used.setdefault(match.group('name'), set()).add(path.name)
    assert set(used) == set(docs_tables.RENDERERS)
    assert 'README.md' in used['status']
    assert {name for name, pages in used.items() if 'benchmarks.md' in pages} == set(docs_tables.RENDERERS) - {'status'}


def test_every_renderer_works_from_the_results_alone_and_says_when_there_are_none(tmp_path, monkeypatch):
    for name, render in docs_tables.RENDERERS.items():
        table = render()
        assert table.endswith('\n') and '|' in table, name
    monkeypatch.setattr(docs_tables, 'RESULTS', tmp_path)             # no benchmark has run
    for name, render in docs_tables.RENDERERS.items():
        table = render()
        assert name == 'status' or table.startswith('Not measured yet'), name
    assert docs_tables.status_table().count('\n') == 2                 # the header only
