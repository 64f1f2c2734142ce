"""Caffe ``.caffemodel`` and mean ``.binaryproto`` files: a protobuf wire-format decoder.

Nothing from Caffe or its generated protobuf classes is needed: the few messages we read
(NetParameter, LayerParameter / V1LayerParameter, BlobProto) are decoded by field number.
"""

from __future__ import annotations

import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from fmap_vpr.errors import WeightsError


def _varint(buf: memoryview, pos: int) -> tuple[int, int]:
    result = shift = 0
    while True:
        if pos >= len(buf):
            raise WeightsError('caffemodel: truncated varint')
        byte = buf[pos]
        pos += 1
        result |= (byte & 0x7F) << shift
        if not byte & 0x80:
            return result, pos
        shift += 7


def _fields(buf: memoryview) -> Iterator[tuple[int, int, int | memoryview]]:
    """Yield (field number, wire type, value) of one serialised message."""
    pos, end = 0, len(buf)
    while pos < end:
        key, pos = _varint(buf, pos)
        number, wire = key >> 3, key & 7
        value: int | memoryview
        if wire == 0:
            value, pos = _varint(buf, pos)
        elif wire == 1:
            value, pos = buf[pos:pos + 8], pos + 8
        elif wire == 2:
            length, pos = _varint(buf, pos)
            value, pos = buf[pos:pos + length], pos + length
        elif wire == 5:
            value, pos = buf[pos:pos + 4], pos + 4
        else:
            raise WeightsError(f'caffemodel: unsupported protobuf wire type {wire}')
        if pos > end:
            raise WeightsError('caffemodel: truncated message')
        yield number, wire, value


def _message(value: int | memoryview) -> memoryview:
    """Return a field's bytes; WeightsError where a varint stands in their place."""
    if isinstance(value, int):
        raise WeightsError('caffemodel: a number where a message or an array belongs')
    return value


def _packed_varints(value: int | memoryview, wire: int) -> list[int]:
    if isinstance(value, int):  # wire type 0
        return [value]
    out, pos = [], 0
    while pos < len(value):
        v, pos = _varint(value, pos)
        out.append(v)
    return out


def decode_blob(buf: memoryview) -> np.ndarray:
    """Decode a BlobProto into a float32 array of its shape (shape or legacy 4-D dims)."""
    legacy: dict[int, int] = {}
    shape: list[int] | None = None
    floats: list[np.ndarray] = []
    doubles: list[np.ndarray] = []
    for number, wire, value in _fields(buf):
        if number in (1, 2, 3, 4) and isinstance(value, int):  # wire type 0
            legacy[number] = value
        elif number == 5:
            floats.append(np.frombuffer(_message(value), '<f4'))
        elif number == 8:
            doubles.append(np.frombuffer(_message(value), '<f8'))
        elif number == 7 and wire == 2:
            shape = []
            for n2, w2, v2 in _fields(_message(value)):
                if n2 == 1:
                    shape += _packed_varints(v2, w2)
    data = (np.concatenate(floats) if floats else
            np.concatenate(doubles).astype(np.float32) if doubles else np.zeros(0, np.float32))
    if shape is None:
        shape = [legacy.get(i, 1) for i in (1, 2, 3, 4)] if legacy else [data.size]
    if int(np.prod(shape)) != data.size:
        raise WeightsError(f'caffemodel: blob of shape {shape} holds {data.size} values')
    return data.astype(np.float32).reshape(shape)


def read_caffemodel(path: str | os.PathLike[str]) -> dict[str, list[np.ndarray]]:
    """Blobs per layer name of a binary ``.caffemodel`` (NetParameter; V1 or current)."""
    path = Path(path)
    if not path.is_file():
        raise WeightsError(f'caffemodel not found: {path}')
    buf = memoryview(path.read_bytes())
    layers: dict[str, list[np.ndarray]] = {}
    try:
        for number, wire, value in _fields(buf):
            if wire != 2 or number not in (100, 2):
                continue
            name_field, blob_field = (1, 7) if number == 100 else (4, 6)
            name, blobs = None, []
            for n2, w2, v2 in _fields(_message(value)):
                if n2 == name_field and w2 == 2:
                    name = bytes(_message(v2)).decode('utf-8')
                elif n2 == blob_field and w2 == 2:
                    blobs.append(decode_blob(_message(v2)))
            if name is not None and blobs:
                layers[name] = blobs
    except (IndexError, UnicodeDecodeError) as exc:
        raise WeightsError(f'{path} is not a valid caffemodel: {exc}') from exc
    if not layers:
        raise WeightsError(f'{path}: no layer with weights found (not a caffemodel?)')
    return layers


def read_mean_binaryproto(path: str | os.PathLike[str]) -> tuple[float, ...]:
    """Per-channel mean (stored channel order, i.e. BGR for Caffe) of a mean.binaryproto."""
    blob = decode_blob(memoryview(Path(path).read_bytes()))
    blob = blob.reshape(-1, *blob.shape[-2:]) if blob.ndim >= 3 else blob.reshape(1, 1, -1)
    return tuple(float(v) for v in blob.reshape(blob.shape[0], -1).mean(axis=1))
