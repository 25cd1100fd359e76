"""How numpy arrays are stored in the database: a segment's observations, actions and MuJoCo
states as .npy bytes (no pickles), written by the trainer and read by it and the exports."""

from __future__ import annotations

from io import BytesIO

import numpy as np


def array_to_bytes(array: np.ndarray) -> bytes:
    buffer = BytesIO()
    np.save(buffer, np.ascontiguousarray(array), allow_pickle=False)
    return buffer.getvalue()


def array_from_bytes(data: bytes) -> np.ndarray:
    return np.load(BytesIO(data), allow_pickle=False)
