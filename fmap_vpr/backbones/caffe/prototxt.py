"""Caffe ``.prototxt`` files: a parser of the protobuf text format into plain dicts."""

from __future__ import annotations

import re
from typing import Any

from fmap_vpr.errors import FmapVprError

Message = dict[str, list[Any]]

_TOKEN = re.compile(r'''\s+|\#[^\n]*|("(?:[^"\\]|\\.)*"|'(?:[^'\\]|\\.)*')|([{}:;,\[\]<>])|'''
                    r'''([^\s{}:;,"'\#\[\]<>]+)''')
_ESCAPES = {'n': '\n', 't': '\t', 'r': '\r', '"': '"', "'": "'", '\\': '\\'}


def _tokenise(text: str) -> list[tuple[str, str]]:
    tokens, pos = [], 0
    while pos < len(text):
        m = _TOKEN.match(text, pos)
        if m is None:
            line = text.count('\n', 0, pos) + 1
            raise FmapVprError(f'prototxt: unexpected character {text[pos]!r} on line {line}')
        pos = m.end()
        if m.group(1) is not None:
            raw = m.group(1)[1:-1]
            tokens.append(('str', re.sub(r'\\(.)', lambda e: _ESCAPES.get(e.group(1),
                                                                          e.group(1)), raw)))
        elif m.group(2) is not None:
            tokens.append(('punct', m.group(2)))
        elif m.group(3) is not None:
            tokens.append(('word', m.group(3)))
    return tokens


def _scalar(word: str) -> bool | int | float | str:
    low = word.lower()
    if low in ('true', 'false'):
        return low == 'true'
    for conv in (int, float):
        try:
            return conv(word)
        except ValueError:
            pass
    if low in ('inf', '-inf', 'nan', 'infinity', '-infinity'):
        return float(low.replace('inity', ''))
    return word  # enum identifier


def parse_prototxt(text: str) -> Message:
    """Parse protobuf text format into ``{field: [values...]}`` (sub-messages are dicts)."""
    tokens = _tokenise(text)
    pos = 0

    def expect_value() -> bool | int | float | str:
        nonlocal pos
        kind, tok = tokens[pos]
        if kind == 'str':
            parts = []
            while pos < len(tokens) and tokens[pos][0] == 'str':
                parts.append(tokens[pos][1])
                pos += 1
            return ''.join(parts)
        if kind == 'word':
            pos += 1
            return _scalar(tok)
        raise FmapVprError(f'prototxt: unexpected {tok!r} where a value was expected')

    def message(closing: str | None) -> Message:
        nonlocal pos
        msg: Message = {}
        while True:
            if pos >= len(tokens):
                if closing is None:
                    return msg
                raise FmapVprError('prototxt: unexpected end of text (missing "}")')
            kind, tok = tokens[pos]
            if kind == 'punct' and tok == closing:
                pos += 1
                return msg
            if kind == 'punct' and tok in ';,':
                pos += 1
                continue
            if kind != 'word':
                raise FmapVprError(f'prototxt: expected a field name, got {tok!r}')
            name = tok
            pos += 1
            if pos < len(tokens) and tokens[pos] == ('punct', ':'):
                pos += 1
            if pos >= len(tokens):
                raise FmapVprError(f'prototxt: field {name} has no value')
            kind, tok = tokens[pos]
            values = msg.setdefault(name, [])
            if kind == 'punct' and tok in '{<':
                pos += 1
                values.append(message('}' if tok == '{' else '>'))
            elif kind == 'punct' and tok == '[':
                pos += 1
                while tokens[pos] != ('punct', ']'):
                    if tokens[pos] == ('punct', ','):
                        pos += 1
                        continue
                    values.append(expect_value())
                pos += 1
            else:
                values.append(expect_value())

    return message(None)


def get_field(msg: Message, key: str, default: object = None) -> Any:
    """Return the first value of field ``key`` of a parsed message (``default`` if absent)."""
    values = msg.get(key)
    return values[0] if values else default


def int_fields(msg: Message, key: str) -> list[int]:
    """Return every value of a repeated integer field."""
    return [int(v) for v in msg.get(key, [])]
