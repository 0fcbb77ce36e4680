"""Self-describing binary records: a JSON header followed by raw numpy arrays.

Used for agent -> collector messages and for the collector's append-only files, where each
record is written length-prefixed so a crash loses at most the record being written.
"""

from __future__ import annotations

import json
import math
import os
import struct
from collections.abc import Iterator
from pathlib import Path
from typing import Any, BinaryIO

import numpy as np

_LENGTH = struct.Struct("<I")


class RecordError(ValueError):
    """A buffer that is not a record."""


def encode_record(header: dict[str, Any], arrays: dict[str, np.ndarray] | None = None) -> bytes:
    arrays = arrays or {}
    specs = []
    payloads = []
    for name, array in arrays.items():
        # unlike ascontiguousarray, np.require keeps 0-d shapes; most arrays already are C-contiguous
        contiguous = array if isinstance(array, np.ndarray) and array.flags.c_contiguous else np.require(array, requirements="C")
        specs.append([name, contiguous.dtype.str, list(contiguous.shape)])
        payloads.append(contiguous.data)  # the buffer itself: join copies it once, tobytes would twice
    head = json.dumps({"header": header, "arrays": specs}, separators=(",", ":")).encode()
    return b"".join([_LENGTH.pack(len(head)), head, *payloads])


def decode_record(buffer: bytes) -> tuple[dict[str, Any], dict[str, np.ndarray]]:
    if len(buffer) < _LENGTH.size:
        raise RecordError(f"record of {len(buffer)} bytes is shorter than its length prefix")
    (head_len,) = _LENGTH.unpack_from(buffer, 0)
    start = _LENGTH.size + head_len
    if start > len(buffer):
        raise RecordError(f"record header of {head_len} bytes overruns a {len(buffer)}-byte buffer")
    try:
        head = json.loads(buffer[_LENGTH.size : start])
        header = head["header"]
        specs = [(str(name), np.dtype(dtype_str), tuple(shape)) for name, dtype_str, shape in head["arrays"]]
        if not isinstance(header, dict):
            raise TypeError(f"header is a {type(header).__name__}, not a mapping")
        if any(not all(isinstance(n, int) and n >= 0 for n in shape) for _, _, shape in specs):
            raise ValueError("array shapes must be non-negative integers")
    except (ValueError, KeyError, TypeError) as error:
        raise RecordError(f"record header is not valid: {error}") from error
    arrays: dict[str, np.ndarray] = {}
    offset = start
    for name, dtype, shape in specs:
        count = math.prod(shape)  # not np.prod: a Python call per array, and no int64 overflow
        end = offset + count * dtype.itemsize
        if end > len(buffer):
            raise RecordError(f"array {name!r} overruns the record")
        arrays[name] = np.frombuffer(buffer, dtype=dtype, count=count, offset=offset).reshape(shape)
        offset = end
    return header, arrays


class RecordWriter:
    """Append-only, length-prefixed record file, flushed after every record. Opening an existing
    file (a restarted writer) first cuts off a record torn by a crash mid-write."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        if self.path.is_file():
            complete = complete_length(self.path)
            if complete < self.path.stat().st_size:
                os.truncate(self.path, complete)
        self._file: BinaryIO = open(self.path, "ab")  # noqa: SIM115 -- open for the writer's lifetime (close())

    def append(self, record: bytes) -> None:
        self._file.write(_LENGTH.pack(len(record)))
        self._file.write(record)
        self._file.flush()

    def close(self) -> None:
        self._file.close()


def complete_length(path: Path) -> int:
    """Bytes of `path` up to the end of its last complete record."""
    data = Path(path).read_bytes()
    offset = 0
    while offset + _LENGTH.size <= len(data):
        (length,) = _LENGTH.unpack_from(data, offset)
        if offset + _LENGTH.size + length > len(data):
            break
        offset += _LENGTH.size + length
    return offset


def read_records(path: Path) -> Iterator[bytes]:
    """Yield each complete record of `path`; a truncated tail (crash mid-write) is skipped."""
    data = Path(path).read_bytes()
    offset = 0
    while offset + _LENGTH.size <= len(data):
        (length,) = _LENGTH.unpack_from(data, offset)
        start = offset + _LENGTH.size
        if start + length > len(data):
            break
        yield data[start : start + length]
        offset = start + length
