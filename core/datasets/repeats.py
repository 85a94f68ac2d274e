"""Repeated frames in tracked features: found from the data alone and repaired at load.

The course files' feature tracker sometimes repeats a frame: every landmark it tracked from the
previous frame keeps that frame's pixels exactly (all four coordinates, which sub-pixel tracking
never does twice), while the landmarks it detects anew in that frame are measured as usual. Each
track that lives through a repeat then lags one frame for the rest of its life: its row at frame
``k`` was measured in the image of frame ``k - n``, ``n`` the repeats after its first sighting.

Measured against the KITTI poses of 0027.npz (91 repeated frames, 46% of its rows in lagging
tracks): as recorded, the stereo motion between frames is zero across each repeat and normal after
it, so vision alone turns 0.87 times the true angle and travels 0.90 times the true distance, and a
landmark triangulated with the true poses drifts forward 3.8% of the camera's motion by its tenth
sighting. After `repair`, the stereo rotation matches (slope 1.00) and the drift is gone (0.3%).
0020, 0022 and 03 repeat 6–14% of their frames in the same way.

`Observations.repeated_frames` finds the repeats; `repair` drops each repeated row (the copy) and moves
every later row of a lagging track back by its lag. A drive without repeats (the generator's, KITTI's)
comes back unchanged. Not the default (``datasets.load(..., repair_repeats=True)``,
``--repair-repeated-frames``): on the course drives it makes vision agree with the truth, but with the
noise `vislam calibrate` then fits, 0020's estimates get worse (README, "Repeated frames").
"""

from __future__ import annotations

import numpy as np

from vislam.core.datasets.base import Observations, Repair


def repair(obs: Observations) -> tuple[Observations, Repair]:
    """The observations with each track's lag removed (module docstring), and what changed."""
    repeated = obs.repeated_frames()
    if not repeated.any():
        return obs, Repair()
    crossed = np.cumsum(repeated)  # repeats up to and including each frame
    frames = obs.frames_of_rows()
    order = np.lexsort((frames, obs.landmark_ids))  # by landmark, then frame
    ids, k = obs.landmark_ids[order], frames[order]
    first_row = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    first_frame = np.repeat(k[first_row], np.diff(np.r_[first_row, ids.size]))
    lag = crossed[k] - crossed[first_frame]
    moved = k - lag
    # a copy lands on the frame of the row it copies
    copy = np.r_[False, (ids[1:] == ids[:-1]) & (moved[1:] == moved[:-1])]
    keep = ~copy
    repaired = Observations.from_triplets(obs.frame_ptr.size - 1, moved[keep], ids[keep], obs.pixels[order][keep])
    return repaired, Repair(int(repeated.sum()), int(copy.sum()), int(np.count_nonzero(keep & (lag > 0))))
