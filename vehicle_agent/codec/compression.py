"""zstd for the target planes: the shipped dictionary and per-thread compressor/decompressor objects.

zstandard's context objects are not thread-safe and decoding runs on Zenoh's callback threads,
so every thread gets its own pair (created once per thread: creating a dictionary-primed
context costs far more than one packet).
"""

from __future__ import annotations

import functools
import threading
from pathlib import Path

import zstandard

import schemas

# Trained by `python -m launcher.train_dictionary` from the builtin scenario (see that script).
DICTIONARY_PATH = Path(schemas.__file__).resolve().parent / "v2v_targets.zdict"
COMPRESSION_LEVEL = 9  # 0.8 B a target smaller than level 3 on these planes, for ~12 us a packet
FRAME_FORMAT = zstandard.FORMAT_ZSTD1_MAGICLESS  # the 4-byte magic number is implied by the packet
MAX_WINDOW_BYTES = 1 << 21  # refuse frames that would make the decoder reserve a larger window


@functools.cache
def shipped_dictionary() -> zstandard.ZstdCompressionDict | None:
    """The dictionary next to the schema, or None when it is not there (packets then use none)."""
    if not DICTIONARY_PATH.exists():
        return None
    return zstandard.ZstdCompressionDict(DICTIONARY_PATH.read_bytes(), dict_type=zstandard.DICT_TYPE_FULLDICT)


def shipped_dictionary_id() -> int:
    dictionary = shipped_dictionary()
    return 0 if dictionary is None else int(dictionary.dict_id())


def compression_parameters(level: int = COMPRESSION_LEVEL) -> zstandard.ZstdCompressionParameters:
    return zstandard.ZstdCompressionParameters.from_level(
        level, format=FRAME_FORMAT, write_content_size=0, write_checksum=0, write_dict_id=0
    )


class _Contexts(threading.local):
    def __init__(self) -> None:
        dictionary = shipped_dictionary()
        self.dictionary_id = 0 if dictionary is None else int(dictionary.dict_id())
        self.compressor = zstandard.ZstdCompressor(dict_data=dictionary, compression_params=compression_parameters())
        self.decompressors: dict[int, zstandard.ZstdDecompressor] = {
            0: zstandard.ZstdDecompressor(format=FRAME_FORMAT, max_window_size=MAX_WINDOW_BYTES)
        }
        if dictionary is not None:
            self.decompressors[self.dictionary_id] = zstandard.ZstdDecompressor(
                dict_data=dictionary, format=FRAME_FORMAT, max_window_size=MAX_WINDOW_BYTES
            )


_contexts = _Contexts()


def compress(raw: bytes) -> tuple[bytes, int]:
    """One zstd frame of `raw` and the id of the dictionary it was compressed with (0: none)."""
    return _contexts.compressor.compress(raw), _contexts.dictionary_id


def known_dictionary(dictionary_id: int) -> bool:
    return dictionary_id in _contexts.decompressors


def decompress(frame: bytes, dictionary_id: int, max_output_bytes: int) -> bytes:
    """Decompress one frame into at most `max_output_bytes` (raises zstandard.ZstdError or KeyError).

    A frame that states its own content size is refused unless it is within the bound, since
    zstandard would allocate that size before looking at the data (a decompression bomb).
    """
    parameters = zstandard.get_frame_parameters(frame, format=FRAME_FORMAT)
    if parameters.content_size != zstandard.CONTENTSIZE_UNKNOWN and parameters.content_size > max_output_bytes:
        raise zstandard.ZstdError(f"frame states {parameters.content_size} bytes, more than {max_output_bytes}")
    return _contexts.decompressors[dictionary_id].decompress(frame, max_output_size=max(max_output_bytes, 1), allow_extra_data=False)
