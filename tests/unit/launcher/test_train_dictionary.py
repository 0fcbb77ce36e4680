"""Training the zstd dictionary of the target planes: reproducible, and written where the codec reads it."""

from __future__ import annotations

from pathlib import Path

import numpy as np

import schemas
from launcher import train_dictionary


def test_writes_the_shipped_dictionary_next_to_the_schema() -> None:
    assert train_dictionary.OUTPUT == Path(schemas.__file__).resolve().parent / "v2v_targets.zdict"


def test_dictionary_training_is_deterministic() -> None:
    rng = np.random.default_rng(0)
    samples = [bytes(rng.integers(0, 4, size=int(rng.integers(200, 2000)), dtype=np.uint8)) + bytes(50) for _ in range(300)]
    first, second = train_dictionary.train(samples, 2048), train_dictionary.train(samples, 2048)
    assert first.as_bytes() == second.as_bytes() and first.dict_id() == second.dict_id()
