"""Repeated frames (vislam.core.datasets.repeats): the repair drops the copies and splits the tracks
through them, leaves other drives alone, and makes the tracks of 0020 and 0027 fit their KITTI poses."""

import dataclasses

import numpy as np
import pytest

from helpers import real_file, with_repeats
from vislam.core import datasets
from vislam.core.datasets import Observations, repeats
from vislam.core.datasets.base import Repair


def clean_tracks(rng, frames=60, landmarks=40):
    """Contiguous tracks with distinct sub-pixel rows, and one landmark seen in every frame (so each
    frame shares a landmark with the one before it)."""
    rows = []
    for lid in range(landmarks):
        start = 0 if lid == 0 else int(rng.integers(0, frames - 3))
        stop = frames if lid == 0 else int(rng.integers(start + 2, min(frames, start + 15) + 1))
        for k in range(start, stop):
            rows.append((k, lid, rng.uniform(10, 1200, 4)))
    k, lid, z = zip(*rows)
    return Observations.from_triplets(frames, np.array(k), np.array(lid), np.array(z))


def test_repair_drops_the_copies_and_splits_each_track_at_the_repeats_it_crossed():
    rng = np.random.default_rng(0)
    clean = clean_tracks(rng)
    repeated = {7, 8, 20, 33, 51}  # two in a row too
    recorded = with_repeats(clean, repeated)
    assert set(np.flatnonzero(recorded.repeated_frames())) == repeated

    repaired, what = repeats.repair(recorded, first_new_id=1000)

    # every recorded row that is not a copy comes back at its frame with its pixels; its landmark is
    # the track's own id before the first repeat it crossed, and a new id per piece after
    frames, ids = recorded.frames_of_rows(), recorded.landmark_ids
    copy = np.array([k in repeated and lid in recorded.frame(k - 1)[0] for k, lid in zip(frames, ids)])
    first = {int(lid): int(frames[ids == lid].min()) for lid in np.unique(ids)}
    piece = [sum(1 for j in repeated if first[int(lid)] < j <= k) for k, lid in zip(frames, ids)]
    expected = {(int(k), int(lid), p, tuple(z)) for k, lid, p, z, c in zip(frames, ids, piece, recorded.pixels, copy) if not c}
    got_frames, got_ids = repaired.frames_of_rows(), repaired.landmark_ids
    assert repaired.count == len(expected) == recorded.count - what.dropped_copies
    assert what.dropped_copies == copy.sum() > 0
    by_row = {(int(k), tuple(z)): int(lid) for k, lid, z in zip(got_frames, got_ids, repaired.pixels)}
    owner = {}  # (recorded id, piece) -> repaired id: one-to-one
    for k, lid, p, z in expected:
        new = by_row[(k, z)]
        assert (new == lid) == (p == 0) and (p == 0 or new >= 1000)
        assert owner.setdefault((lid, p), new) == new
    assert len(set(owner.values())) == len(owner)
    assert what.new_landmarks == sum(1 for _, p in owner if p > 0) > 0
    assert what.repeated_frames == len(repeated)
    assert not repaired.repeated_frames().any()


def test_a_frame_is_repeated_only_when_every_shared_row_is_identical():
    rng = np.random.default_rng(1)
    recorded = with_repeats(clean_tracks(rng), {10})
    frames = recorded.frames_of_rows()
    pixels = recorded.pixels.copy()
    shared = np.flatnonzero((frames == 10) & np.isin(recorded.landmark_ids, recorded.frame(9)[0]))
    assert shared.size >= 2
    pixels[shared[0], 0] += 0.01  # one row measured anew: frame 10 is not a repeat
    changed = Observations(recorded.frame_ptr, recorded.landmark_ids, pixels)
    assert not changed.repeated_frames()[10]
    assert repeats.repair(changed)[1].repeated_frames == 0


def test_drives_without_repeats_come_back_unchanged():
    for name in ("synthetic-small", "kitti00-vo"):
        raw = datasets.load(name)
        repaired, what = repeats.repair(raw.observations)
        assert repaired is raw.observations and what == Repair()
        assert raw.repair is None and raw.repeated_frames == 0
        assert datasets.load(name, repair_repeats=True).repair == Repair()


def track_fit_sigma(dataset, ids, tracks=400):
    """MAD sigma (px) of the pixel residuals of the first ``tracks`` landmarks of ``ids`` with three
    or more near sightings (disparity > 3 px, depth < 40 m) inside the truth, each triangulated at the
    true poses (`StereoCamera.triangulate_views`: the smoother's cost for one point, poses held)."""
    cam, obs = dataset.camera, dataset.observations
    covered = np.isin(obs.frames_of_rows(), dataset.gt_frames) & cam.valid(obs.pixels, 3.0, 40.0)
    world_T_imu = np.full((dataset.num_frames, 4, 4), np.nan)
    world_T_imu[dataset.gt_frames] = dataset.gt_world_T_imu
    frames, residuals, used = obs.frames_of_rows(), [], 0
    for lid in ids:
        rows = np.flatnonzero(covered & (obs.landmark_ids == lid))
        if rows.size < 3:
            continue
        T, z = world_T_imu[frames[rows]], obs.pixels[rows]
        m = cam.triangulate_views(T, z, cam.triangulate(T[0], z[:1], 1.0)[0][0])
        residuals.append(z - np.array([cam.project(T_j, m[None])[0] for T_j in T]))
        used += 1
        if used == tracks:
            break
    return 1.4826 * float(np.median(np.abs(np.concatenate(residuals))))


@pytest.mark.parametrize("stem, repeated", [("0020", 152), pytest.param("0027", 91, marks=pytest.mark.slow)])
def test_repaired_tracks_fit_the_kitti_poses_like_tracks_that_crossed_no_repeat(stem, repeated):
    path = real_file(f"{stem}.npz")
    real_file(f"{stem}_gt_poses.txt")
    recorded = datasets.load(path)
    repaired = datasets.load(path, repair_repeats=True)
    assert recorded.repeated_frames == repaired.repair.repeated_frames == repeated
    obs = recorded.observations
    crossed = np.cumsum(obs.repeated_frames())[obs.frames_of_rows()]
    ids = obs.landmark_ids
    order = np.lexsort((crossed, ids))
    first = np.r_[True, ids[order][1:] != ids[order][:-1]]
    start = np.repeat(crossed[order][first], np.diff(np.r_[np.flatnonzero(first), ids.size]))
    through = np.unique(ids[order][crossed[order] > start])  # tracks that crossed a repeat
    others = np.setdiff1d(np.unique(ids), through)
    pieces = np.unique(repaired.observations.landmark_ids)
    pieces = pieces[np.isin(pieces, through) | (pieces >= recorded.num_landmarks)]
    # Measured (MAD sigma): crossed no repeat 0.63 px (0020) / 0.71 px (0027); crossed one, as recorded
    # 2.81 / 3.47 px, repaired 0.59 / 0.58 px (moving the later rows back by the repeats crossed, the
    # repair before this one, left 1.38 / 2.24 px on random samples). Each value pools 1,000 rows or
    # more, so its sampling error is a few per cent: 15% leaves room for the groups' different depths
    # and lies far below the faults (x1.8 and more); twice the clean value lies below both recorded ones.
    clean = track_fit_sigma(recorded, others)
    assert track_fit_sigma(recorded, through) > 2.0 * clean
    assert track_fit_sigma(repaired, pieces) < 1.15 * clean


def test_the_command_line_counts_repeats_and_repairs_them_on_request(tmp_path, capsys, caplog):
    from vislam.bench.cli import main
    from vislam.bench.runner import Selection, load_selected
    from vislam.core.datasets import synthetic

    drive = datasets.load("synthetic-small")
    obs = drive.observations
    pixels = obs.pixels.copy()
    for k in (30, 61):  # the rows shared with the frame before copy it
        ids_a, _ = obs.frame(k - 1)
        rows = np.arange(obs.frame_ptr[k], obs.frame_ptr[k + 1])
        for r in rows[np.isin(obs.landmark_ids[rows], ids_a)]:
            pixels[r] = obs.pixels[obs.frame_ptr[k - 1] + np.flatnonzero(ids_a == obs.landmark_ids[r])[0]]
    path = tmp_path / "repeated.npz"
    synthetic.save(dataclasses.replace(drive, observations=Observations(obs.frame_ptr, obs.landmark_ids, pixels)), path)

    assert main(["datasets", "--check", str(path)]) == 0
    out = capsys.readouterr().out
    assert "repeated_frames                2" in out and "WARNING: the tracker repeated 2 frames" in out
    assert load_selected(path).repair is None
    assert "repeated 2 frames" in caplog.text  # runs warn about repeats used as recorded
    repaired = load_selected(path, Selection(repair_repeats=True))
    assert repaired.repair.repeated_frames == 2 and repaired.repeated_frames == 2
    assert not repaired.observations.repeated_frames().any()
    # a selection is repaired with the repeats of the whole recording: frame 30 is the range's fifth
    part = load_selected(path, Selection(frame_range=(26, 60), feature_stride=3, repair_repeats=True))
    assert part.repair.repeated_frames == 1 and part.num_landmarks >= drive.num_landmarks
