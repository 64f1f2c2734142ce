"""The documentation's pointers to tests name tests that exist."""

import re
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize('doc', ['docs/robustness.md'])
def test_every_test_a_document_names_exists(doc):
    text = (REPO / doc).read_text()
    named = re.findall(r'`(test_\w+\.py)(?:::(\w+))?`', text)
    assert len(named) > 20
    missing = []
    for file, name in named:
        path = REPO / 'test' / file
        if not path.is_file() or (name and not re.search(rf'^def {name}\(', path.read_text(),
                                                          re.M)):
            missing.append(f'{file}::{name}' if name else file)
    assert not missing, f'{doc} names tests that do not exist: {missing}'


def _generated_p95_at_60hz() -> set[str]:
    """The 60 Hz p95 latencies docs/benchmarks.md (made by `make bench`) reports."""
    text = (REPO / 'docs/benchmarks.md').read_text()
    found = set(re.findall(r'\| p95 latency at 60 Hz[^|]*\| [^|]*\| ([\d.]+) ms \|', text))
    assert len(found) >= 1, 'docs/benchmarks.md reports no p95 latency at 60 Hz'
    return found


def test_readme_quotes_the_generated_latency_figures():
    """Every 60 Hz p95 figure the README gives is one docs/benchmarks.md reports."""
    readme = (REPO / 'README.md').read_text().replace('\n', ' ')
    sentences = [s for s in re.split(r'\.\s', readme) if '60 Hz' in s and 'p95' in s]
    quoted = [q for s in sentences
              for q in re.findall(r'([\d.]+(?:-[\d.]+)?) ms(?! of CPU)', s.split('p95', 1)[1])]
    assert quoted, 'the README quotes no 60 Hz p95 latency'
    generated = _generated_p95_at_60hz()
    wrong = [q for q in quoted if q not in generated]
    assert not wrong, f'README 60 Hz p95 figures {wrong} are not in docs/benchmarks.md {generated}'
