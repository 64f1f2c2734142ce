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


def _generated_p95_at_60hz() -> dict[str, str]:
    """The 60 Hz p95 latencies docs/benchmarks.md (made by `make bench`) reports, by row."""
    text = (REPO / 'docs/benchmarks.md').read_text()
    found = dict(re.findall(r'\| (p95 latency at 60 Hz[^|]*) \| [^|]*\| ([\d.]+) ms \|', text))
    assert 'p95 latency at 60 Hz (960x540 rgb8, 10 s)' in found, (
        'docs/benchmarks.md reports no p95 latency at 60 Hz with the defaults')
    return found


def _quoted_p95_at_60hz(text: str) -> list[str]:
    """The p95 figures (ms) of the sentences of ``text`` about 60 Hz."""
    text = text.replace('\n', ' ')
    sentences = [s for s in re.split(r'\.\s', text) if '60 Hz' in s and 'p95' in s]
    return [q for s in sentences
            for q in re.findall(r'([\d.]+(?:-[\d.]+)?) ms(?! of CPU)', s.split('p95', 1)[1])]


def test_readme_quotes_the_generated_latency_figure():
    """The README gives one 60 Hz p95 figure: the one docs/benchmarks.md has for the defaults."""
    quoted = _quoted_p95_at_60hz((REPO / 'README.md').read_text())
    generated = _generated_p95_at_60hz()['p95 latency at 60 Hz (960x540 rgb8, 10 s)']
    assert quoted == [generated], (
        f'README 60 Hz p95 figures {quoted}, docs/benchmarks.md (defaults): {generated}')


@pytest.mark.parametrize('doc', sorted(
    p.name for p in (REPO / 'docs').glob('*.md') if p.name != 'benchmarks.md'))
def test_docs_quote_no_other_latency_figures(doc):
    """A hand-written document's 60 Hz p95 figures are ones docs/benchmarks.md reports."""
    quoted = _quoted_p95_at_60hz((REPO / 'docs' / doc).read_text())
    generated = set(_generated_p95_at_60hz().values())
    wrong = [q for q in quoted if q not in generated]
    assert not wrong, f'{doc}: 60 Hz p95 figures {wrong} are not in docs/benchmarks.md'


def test_readme_links_exist():
    """Every document the README links to exists (they were moved out of it)."""
    readme = (REPO / 'README.md').read_text()
    links = re.findall(r'\]\(([^)#]+)\)', readme)
    assert len(links) > 10
    missing = [link for link in links if not (REPO / link).exists()]
    assert not missing, missing


@pytest.mark.parametrize('node', ['RECOGNITION', 'CALIBRATION', 'MAPPING'])
def test_every_parameter_is_in_the_parameter_tables(node):
    """docs/ros_nodes.md, the one home of the parameter tables, lists every node parameter."""
    from fmap_vpr.ros import node_parameters
    text = (REPO / 'docs/ros_nodes.md').read_text()
    section = text.split('\n## Parameters\n', 1)[1].split('\n## ', 1)[0]
    listed = {name for cell in re.findall(r'^\| ([^|]+) \|', section, re.M)
              for name in re.findall(r'`([a-z_]+)`', cell)}
    missing = [s.name for s in getattr(node_parameters, node) if s.name not in listed]
    assert not missing, f'docs/ros_nodes.md has no row for {missing}'


@pytest.mark.slow
def test_the_python_api_of_the_usage_page_runs(gp):
    """docs/usage.md's Python API example, on real Gardens Point frames, does what it says."""
    import numpy as np

    import fmap_vpr
    from fmap_vpr.images import list_images, read_image
    text = (REPO / 'docs/usage.md').read_text()
    code = re.search(r'## Python API\n\n```python\n(.*?)```', text, re.S).group(1)
    scope = {'reference_images': [read_image(p) for p in list_images(gp / 'day_right')],
             'query_images': [read_image(p) for p in list_images(gp / 'night_right')[:61]]}
    exec(compile(code, 'docs/usage.md', 'exec'), scope)  # the page's own code
    ref, qry, kept = scope['ref'], scope['qry'], scope['kept']
    assert ref.shape == (200, 672, 5) and qry.shape == (61, 672, 5)
    assert 0 < len(kept) <= 672 and list(kept) == sorted(kept)
    # the fast matcher against the plain function on the same masked descriptors
    refs = fmap_vpr.flatten_descriptors(ref, kept)
    best, quality = fmap_vpr.match(fmap_vpr.flatten_descriptors(qry[60], kept), refs, 10)
    assert scope['best'] == best and np.isclose(scope['quality'], quality)
    assert scope['accepted'] == (quality <= 0.1)


def _documented_commands() -> list[tuple[str, str, str]]:
    """Every ``fmap-vpr SUB ...`` the README and docs/ write: (document, subcommand, rest)."""
    found = []
    for path in [REPO / 'README.md', *sorted((REPO / 'docs').glob('*.md'))]:
        text = path.read_text().replace('\\\n', ' ')  # a command continued over lines
        for line in text.splitlines():
            for sub, rest in re.findall(r'fmap-vpr ([a-z][a-z0-9-]*)([^`|\n;#]*)', line):
                found.append((path.name, sub, rest))
    return found


def test_every_documented_command_and_flag_exists():
    """Each `fmap-vpr SUB [KIND] --flag` of the documents is one the parser accepts."""
    import argparse

    from fmap_vpr.cli import build_parser

    def commands(parser):
        return next((a.choices for a in parser._actions
                     if isinstance(a, argparse._SubParsersAction)), {})

    def flags(parser):
        return {o for a in parser._actions for o in a.option_strings}

    top = commands(build_parser())
    documented = _documented_commands()
    assert len(documented) > 50
    wrong = []
    for doc, sub, rest in documented:
        if sub not in top:
            wrong.append(f'{doc}: fmap-vpr {sub}')
            continue
        kinds, words = commands(top[sub]), rest.split()
        if kinds and words and words[0] in kinds:
            known = flags(kinds[words[0]])
        elif kinds:  # `convert KIND ...` or no kind: a flag of any of them
            known = set().union(*(flags(k) for k in kinds.values()))
        else:
            known = flags(top[sub])
        wrong += [f'{doc}: fmap-vpr {sub} {flag}'
                  for flag in re.findall(r'(?<![\w-])(--[a-z][a-z0-9-]*)', rest)
                  if flag not in known]
    assert not wrong, f'documented commands or flags that do not exist: {wrong}'


def test_every_documented_node_parameter_exists():
    """Each `-p name:=value` the documents give a node is a parameter of the nodes."""
    from fmap_vpr.ros import node_parameters
    known = {s.name for node in ('RECOGNITION', 'CALIBRATION', 'MAPPING')
             for s in getattr(node_parameters, node)}
    given = []
    for path in [REPO / 'README.md', *sorted((REPO / 'docs').glob('*.md'))]:
        given += [(path.name, name)
                  for name in re.findall(r'(?<!\w)-p ([a-z_]+):=', path.read_text())]
    assert len(given) > 10
    wrong = [f'{doc}: -p {name}' for doc, name in given
             if name not in known and name != 'name']  # `-p name:=value`, the syntax
    assert not wrong, f'documented node parameters that do not exist: {wrong}'


def test_every_documented_params_file_exists():
    """Each `--params-file config/X.yaml` of the documents is a shipped config file."""
    named = {(path.name, name)
             for path in [REPO / 'README.md', *sorted((REPO / 'docs').glob('*.md'))]
             for name in re.findall(r'(?<![\w/)])(config/[\w.]+\.yaml)', path.read_text())}
    assert named
    missing = [f'{doc}: {name}' for doc, name in sorted(named) if not (REPO / name).is_file()]
    assert not missing, f'documented config files that do not exist: {missing}'


def test_every_documented_import_exists():
    """Each `from fmap_vpr... import NAME` of the documents' code imports (modules move)."""
    import importlib
    imports = [(path.name, module, name.strip())
               for path in [REPO / 'README.md', *sorted((REPO / 'docs').glob('*.md'))]
               for module, names in re.findall(r'^\s*from (fmap_vpr[\w.]*) import ([\w, ]+)$',
                                               path.read_text(), re.M)
               for name in names.split(',')]
    assert len(imports) > 5
    wrong = []
    for doc, module, name in imports:
        try:
            found = hasattr(importlib.import_module(module), name)
        except ImportError:
            found = False
        if not found:
            wrong.append(f'{doc}: from {module} import {name}')
    assert not wrong, f'documented imports that fail: {wrong}'


#: Keys of a converted bag's ``custom_data`` (docs/datasets.md), not Python names.
BAG_CUSTOM_DATA_KEYS = {'fps', 'frame_indices', 'kind', 'options', 'origin', 'origin_utm',
                        'pose_frame', 'position_frame', 'source'}


def test_every_documented_python_name_exists():
    """Each `fmap_vpr.module[.name]` the documents write is a module or one of its names."""
    import importlib

    def resolves(dotted: str) -> bool:
        parts = dotted.split('.')
        for i in range(len(parts), 0, -1):
            try:
                obj = importlib.import_module('.'.join(parts[:i]))
            except ImportError:
                continue
            for attribute in parts[i:]:
                if not hasattr(obj, attribute):
                    return False
                obj = getattr(obj, attribute)
            return True
        return False

    named = {(path.name, name)
             for path in [REPO / 'README.md', *sorted((REPO / 'docs').glob('*.md'))]
             for name in re.findall(r'`(fmap_vpr(?:\.\w+)+)', path.read_text())}
    assert len(named) > 50
    wrong = [f'{doc}: {name}' for doc, name in sorted(named)
             if name.removeprefix('fmap_vpr.') not in BAG_CUSTOM_DATA_KEYS and not resolves(name)]
    assert not wrong, f'documented Python names that do not exist: {wrong}'
