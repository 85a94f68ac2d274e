"""Repeated frames (vislam.core.datasets.repeats): the repair inverts the tracker's lag exactly on a
drive made with it, leaves other drives alone, and makes 0020 and 0027 agree with their KITTI poses."""

import dataclasses

import numpy as np
import pytest

from helpers import real_file, with_lag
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


def test_repair_inverts_the_lag_of_tracks_through_repeated_frames():
    rng = np.random.default_rng(0)
    clean = clean_tracks(rng)
    repeated = {7, 8, 20, 33, 51}  # two in a row too
    recorded = with_lag(clean, repeated)
    assert set(np.flatnonzero(recorded.repeated_frames())) == repeated

    repaired, what = repeats.repair(recorded)

    # each clean row comes back at its own frame, except the last n of a track that crossed n repeats
    # (the recording ends before the tracker reports them)
    frames, ids = clean.frames_of_rows(), clean.landmark_ids
    expected = []
    for lid in np.unique(ids):
        own = frames[ids == lid]
        crossed = sum(1 for j in repeated if own[0] < j <= own[-1])
        expected += [(int(k), int(lid)) for k in own[: own.size - crossed]]
    got = list(zip(repaired.frames_of_rows().tolist(), repaired.landmark_ids.tolist()))
    assert sorted(got) == sorted(expected)
    lookup = {(int(k), int(l)): z for k, l, z in zip(frames, ids, clean.pixels)}
    assert all(np.array_equal(z, lookup[key]) for key, z in zip(got, repaired.pixels))
    assert what.repeated_frames == len(repeated)
    assert what.dropped_copies == recorded.count - repaired.count
    assert what.moved_rows > 0
    assert not repaired.repeated_frames().any()


def test_a_frame_is_repeated_only_when_every_shared_row_is_identical():
    rng = np.random.default_rng(1)
    recorded = with_lag(clean_tracks(rng), {10})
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


def forward_drift(dataset, min_age=8):
    """Median, over sightings at least ``min_age`` frames after a landmark's first, of how far the point
    triangulated with the true pose moved along the camera's own motion since that first sighting
    (``(p_j - p_0) . (c_j - c_0) / |c_j - c_0|^2``): 0 for measurements at the right frames, the
    fraction of the motion a lagging track misses otherwise. Near points only (disparity > 4 px, < 30 m)."""
    cam, obs = dataset.camera, dataset.observations
    n = dataset.gt_frames.size
    world_T_cam = dataset.gt_world_T_imu @ cam.imu_T_cam
    k = obs.frames_of_rows()
    use = (k < n) & cam.valid(obs.pixels, 4.0, 30.0)
    k, ids = k[use], obs.landmark_ids[use]
    q = cam.triangulate_camera(obs.pixels[use])
    p = np.einsum("nij,nj->ni", world_T_cam[k, :3, :3], q) + world_T_cam[k, :3, 3]
    c = world_T_cam[k, :3, 3]
    order = np.lexsort((k, ids))
    ids, k, p, c = ids[order], k[order], p[order], c[order]
    first = np.flatnonzero(np.r_[True, ids[1:] != ids[:-1]])
    start = np.repeat(first, np.diff(np.r_[first, ids.size]))
    moved = c - c[start]
    far = (k - k[start] >= min_age) & (np.einsum("ij,ij->i", moved, moved) > 1.0)
    return float(np.median(np.einsum("ij,ij->i", p[far] - p[start][far], moved[far]) / np.einsum("ij,ij->i", moved[far], moved[far])))


@pytest.mark.parametrize("stem, repeated", [("0020", 152), ("0027", 91)])
def test_repair_makes_the_course_drives_agree_with_their_kitti_poses(stem, repeated):
    path = real_file(f"{stem}.npz")
    real_file(f"{stem}_gt_poses.txt")
    recorded = datasets.load(path)
    repaired = datasets.load(path, repair_repeats=True)
    assert recorded.repeated_frames == repaired.repair.repeated_frames == repeated
    # A track that crossed n repeats lags n frames, so its point drifts forward by the share of the
    # motion since its first sighting that it did not see: about the repeat rate (8% of 0027's frames,
    # 14% of 0020's) for a lagging track, diluted by the tracks that crossed none. Measured as recorded:
    # 3.8% on 0027 (3.9% and 3.4% on its halves), 12.3% on 0020. Repaired, only stereo noise is left,
    # with no direction along the motion: 0.3% on 0027 (-0.2% and 0.9% on its halves), -0.5% on 0020.
    # 1% sits above every repaired half, 2.5% below every recorded one.
    assert forward_drift(recorded) > 0.025
    assert abs(forward_drift(repaired)) < 0.01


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
