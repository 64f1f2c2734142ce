"""Print the size of the node modules and the largest functions of a package.

Lines per module (as ``wc -l`` counts them) for every ``*_node.py``, then the ``--top``
largest functions and methods (from ``def`` to their last line, decorators and docstring
included), so a change to the node structure can be given before/after figures::

    python scripts/code_size.py                  # fmap_vpr/ros, the 10 largest
    python scripts/code_size.py fmap_vpr --top 20
"""

from __future__ import annotations

import argparse
import ast
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def functions(path: Path) -> list[tuple[int, str]]:
    """Return ``(lines, 'module:Class.function')`` of every function defined in ``path``."""
    tree = ast.parse(path.read_text(), str(path))
    out: list[tuple[int, str]] = []

    def visit(node: ast.AST, prefix: str) -> None:
        for child in ast.iter_child_nodes(node):
            if isinstance(child, ast.FunctionDef | ast.AsyncFunctionDef):
                first = min([child.lineno, *(d.lineno for d in child.decorator_list)])
                end = child.end_lineno or child.lineno
                out.append((end - first + 1, f'{path.stem}:{prefix}{child.name}'))
                visit(child, f'{prefix}{child.name}.')
            elif isinstance(child, ast.ClassDef):
                visit(child, f'{prefix}{child.name}.')

    visit(tree, '')
    return out


def main(argv: list[str] | None = None) -> int:
    """Print the node modules' lines and the largest functions."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument('folder', nargs='?', default='fmap_vpr/ros',
                        help='package folder, relative to the repository (default %(default)s)')
    parser.add_argument('--top', type=int, default=10, help='functions listed (default 10)')
    args = parser.parse_args(argv)
    folder = ROOT / args.folder
    files = sorted(folder.rglob('*.py'))
    print('lines  node module')
    for path in files:
        if path.stem.endswith('_node'):
            print(f'{len(path.read_text().splitlines()):5d}  {path.relative_to(ROOT)}')
    print(f'\nlines  largest functions in {args.folder}')
    ranked = sorted((f for path in files for f in functions(path)), reverse=True)
    for lines, name in ranked[:args.top]:
        print(f'{lines:5d}  {name}')
    return 0


if __name__ == '__main__':
    raise SystemExit(main())
