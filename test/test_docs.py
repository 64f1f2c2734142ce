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
