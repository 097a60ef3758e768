"""``--sky heuristic``: the embedded classical sky detector as a backend.

The detection rule itself is the pure function
:func:`stereo_data_engine.masks.detect_sky_heuristic`; this wrapper only
gives it the backend interface and an identity for the metadata.
"""

from __future__ import annotations

import numpy as np

from ..masks import detect_sky_heuristic
from .base import BackendIdentity, FrameRef


class HeuristicSky:
    identity = BackendIdentity(kind="heuristic", spec="heuristic")

    def __call__(self, left: np.ndarray, disparity: np.ndarray, *, ref: FrameRef) -> np.ndarray:  # noqa: ARG002
        return detect_sky_heuristic(left, disparity)
