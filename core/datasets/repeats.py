"""Repeated frames in tracked features: found from the data alone and repaired at load.

The course files' feature tracker sometimes repeats a frame: every landmark it tracked from the
previous frame keeps that frame's pixels exactly (all four coordinates, which sub-pixel tracking
never does twice), while the landmarks it detects anew in that frame are measured as usual. After
the repeat a track goes on under the same id, but on another point of the scene: taken alone, its
rows before and its rows after the repeat each fit one point at their own frames.

Measured against the KITTI poses (`tests/test_repeats.py`, pixel residuals of tracks triangulated at
the true poses, MAD sigma; near points): tracks that cross no repeat fit to 0.63 px on 0020 and
0.71 px on 0027. Tracks that cross one fit to 2.81 and 3.47 px as recorded; split at each repeat, their
pieces fit to 0.59 and 0.58 px, like the others. Moving each later row back by the repeats it crossed
(the model of a track that lags, which this repair replaced) left 1.38 and 2.24 px.

`Observations.repeated_frames` finds the repeats; `repair` drops each repeated row (the copy) and
gives every piece of a track after a repeat a landmark id of its own, numbered from
``first_new_id`` on. A drive without repeats (the generator's, KITTI's) comes back unchanged. Not the
default (``datasets.load(..., repair_repeats=True)``, ``--repair-repeated-frames``; docs/datasets.md).
"""

from __future__ import annotations

import numpy as np

from vislam.core.datasets.base import Observations, Repair


def repair(obs: Observations, repeated: np.ndarray | None = None, first_new_id: int = 0) -> tuple[Observations, Repair]:
    """The observations with the copies dropped and each track split at the repeats it crossed
    (module docstring), and what changed. ``repeated`` (T,) bool: the repeated frames, found in
    ``obs`` when None (a selection passes those of the whole recording). New ids start at
    ``max(first_new_id, largest id + 1)``."""
    repeated = obs.repeated_frames() if repeated is None else np.asarray(repeated, dtype=bool)
    if not repeated.any():
        return obs, Repair()
    crossed = np.cumsum(repeated)  # repeats up to and including each frame
    frames = obs.frames_of_rows()
    order = np.lexsort((frames, obs.landmark_ids))  # by landmark, then frame
    ids, k = obs.landmark_ids[order], frames[order]
    first_row = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    first_frame = np.repeat(k[first_row], np.diff(np.r_[first_row, ids.size]))
    piece = crossed[k] - crossed[first_frame]  # repeats crossed since the track's first sighting
    # a copy: a row at a repeated frame of a track seen in the frame before
    copy = repeated[k] & np.r_[False, (ids[1:] == ids[:-1]) & (k[1:] == k[:-1] + 1)]
    keep = ~copy
    later = keep & (piece > 0)
    _, new = np.unique(ids[later] * (int(piece.max()) + 1) + piece[later], return_inverse=True)
    out = ids.copy()
    out[later] = max(int(first_new_id), int(ids.max()) + 1) + new
    repaired = Observations.from_triplets(obs.frame_ptr.size - 1, k[keep], out[keep], obs.pixels[order][keep])
    return repaired, Repair(int(repeated.sum()), int(copy.sum()), int(new.max(initial=-1)) + 1)
