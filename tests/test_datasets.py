"""Dataset layer: every release loads, round trips, selection, the extrinsic self-check, validation."""

import numpy as np
import pytest
from helpers import course_arrays, dense, real_file
from vislam.core import datasets, se3
from vislam.core.datasets import DatasetError, course2021, course2025, synthetic
from vislam.core.extrinsic_check import check_extrinsic

REAL = {  # name: (frames, features) from ../shared/data/README.md
    "0020.npz": (1104, 260), "0022.npz": (800, 3220), "0027.npz": (1106, 3950), "03.npz": (1010, 5105),
}


def assert_same_data(a, b):
    assert np.array_equal(a.observations.frame_ptr, b.observations.frame_ptr)
    assert np.array_equal(a.observations.landmark_ids, b.observations.landmark_ids)
    assert np.allclose(a.observations.pixels, b.observations.pixels)
    assert np.allclose(a.velocities, b.velocities)
    assert np.allclose(a.timestamps, b.timestamps)
    assert np.allclose(a.camera.cam_T_imu, b.camera.cam_T_imu, atol=1e-12)
    for f in ("fsu", "fsv", "cu", "cv", "baseline"):
        assert np.isclose(getattr(a.camera, f), getattr(b.camera, f))


@pytest.mark.parametrize("name", sorted(REAL))
def test_real_files_load(name):
    ds = datasets.load(real_file(name))
    frames, features = REAL[name]
    assert ds.num_frames == frames and ds.num_landmarks == features
    assert ds.velocities.shape == (frames, 6) and np.all(np.diff(ds.timestamps) > 0)
    px = ds.observations.pixels
    assert not np.any(np.all(px == -1, axis=1)), "missing observations must not be stored"
    # rectified: vL == vR to under a pixel
    assert np.median(np.abs(px[:, 1] - px[:, 3])) < 1.0
    stats = ds.statistics()
    assert 0.001 <= stats["nonpositive_disparity"] / stats["observations"] <= 0.07 or name == "0020.npz"


def test_sparse_reader_matches_dense_file(tmp_path, small_drive):
    path = tmp_path / "dense.npz"
    np.savez(path, **course_arrays(small_drive))
    assert_same_data(datasets.load(path), small_drive)
    np.savez_compressed(path, **course_arrays(small_drive, features=np.asfortranarray(dense(small_drive))))
    assert_same_data(datasets.load(path), small_drive)


def test_synthetic_save_roundtrip(tmp_path, small_drive):
    path = tmp_path / "synth.npz"
    synthetic.save(small_drive, path)
    loaded = datasets.load(path)
    assert loaded.release == "2019/2020"
    assert_same_data(loaded, small_drive)
    assert np.allclose(loaded.gt_world_T_imu, small_drive.gt_world_T_imu)
    assert np.allclose(loaded.gt_landmarks, small_drive.gt_landmarks)


def test_synthetic_is_seeded_and_consistent(small_drive):
    again = synthetic.generate(synthetic.preset("small"))
    assert np.array_equal(again.observations.pixels, small_drive.observations.pixels)
    other = synthetic.generate(synthetic.preset("small", seed=1))
    assert not np.allclose(other.velocities[:50], small_drive.velocities[:50])
    # the noise-free pixels are the projections of the true landmarks from the true poses
    clean = synthetic.generate(synthetic.preset("small", pixel_sigma=0.0))
    for k in (0, 60, 119):
        ids, px = clean.observations.frame(k)
        assert np.allclose(clean.camera.project(clean.gt_world_T_imu[k], clean.gt_landmarks[ids]), px, atol=1e-9)
        assert np.all(clean.camera.disparity(px) > 0)
    # tracks are contiguous and of useful length
    assert np.median(np.diff(small_drive.observations.frame_ptr)) > 30


def test_2021_layout_applies_the_x_flip(tmp_path, small_drive):
    true_imu_T_cam = small_drive.camera.imu_T_cam
    arrays = course_arrays(small_drive, rotational_velocity=None, cam_T_imu=None)
    arrays["angular_velocity"] = small_drive.velocities[:, 3:].T
    arrays["imu_T_cam"] = course2021.VELOCITY_T_FILE_IMU @ true_imu_T_cam  # the file's frame
    path = tmp_path / "03like.npz"
    np.savez_compressed(path, **arrays)
    ds = datasets.load(path)
    assert ds.release == "2021-24"
    assert_same_data(ds, small_drive)
    assert check_extrinsic(ds).yaw_rate_correlation > 0.9
    unfixed = course2021.cam_T_imu_from(arrays["imu_T_cam"], flip=False)
    assert check_extrinsic(ds, unfixed).yaw_rate_correlation < -0.9


def test_2025_layout(tmp_path, small_drive):
    cam = small_drive.camera
    regular_T_optical = se3.inverse(course2025.OPTICAL_T_REGULAR)
    right_T_left = np.eye(4)
    right_T_left[0, 3] = -cam.baseline
    f = dense(small_drive)
    shift = 5.0  # the right camera's cx, absorbed into uR
    f[2][f[2] != -1] += -shift
    data = {
        "v_t": small_drive.velocities[:, :3], "w_t": small_drive.velocities[:, 3:],
        "timestamps": small_drive.timestamps[:, None], "features": f,
        "K_l": np.array([[cam.fsu, 0, cam.cu], [0, cam.fsv, cam.cv], [0, 0, 1]]),
        "K_r": np.array([[cam.fsu, 0, cam.cu - shift], [0, cam.fsv, cam.cv], [0, 0, 1]]),
        "extL_T_imu": regular_T_optical @ cam.cam_T_imu,
        "extR_T_imu": regular_T_optical @ right_T_left @ cam.cam_T_imu,
        "unknown_key": "tolerated",
        "gt_world_T_imu": np.moveaxis(small_drive.gt_world_T_imu, 0, -1),
    }
    path = tmp_path / "dataset99.npy"
    np.save(path, data, allow_pickle=True)
    ds = datasets.load(path)
    assert ds.release == "2025"
    assert_same_data(ds, small_drive)
    assert np.allclose(ds.gt_world_T_imu, small_drive.gt_world_T_imu) and ds.gt_landmarks is None


def test_real_03_extrinsic_fix_sign():
    path = real_file("03.npz")
    ds = datasets.load(path)
    fixed = check_extrinsic(ds)
    unfixed = check_extrinsic(ds, course2021.cam_T_imu_from(np.load(path)["imu_T_cam"], flip=False))
    assert fixed.yaw_rate_correlation > 0.5 and not fixed.looks_wrong
    assert unfixed.yaw_rate_correlation < -0.5 and unfixed.looks_wrong


def test_the_extrinsic_check_judges_nothing_without_frame_pairs_that_share_landmarks(small_drive):
    sparse = small_drive.select(feature_stride=60)  # a landmark id in 60: a frame pair shares fewer than 8
    check = check_extrinsic(sparse)
    assert check.frames_used < 3 and not check.judged and not check.looks_wrong
    assert check.summary().startswith("not checked:") and "WARNING" not in check.summary()
    assert check_extrinsic(small_drive).judged


def test_kitti00_vo_builtin():
    ds = datasets.load("kitti00-vo")
    assert ds.num_frames == 135 and ds.num_landmarks == 26136
    assert ds.gt_kind == "reference"
    # velocities derived from the reference poses: integrating the step means gives back the poses
    steps = se3.log(se3.inverse(ds.gt_world_T_imu[:-1]) @ ds.gt_world_T_imu[1:]) / np.diff(ds.timestamps)[:, None]
    assert np.abs(ds.velocities[:-1] - steps).max() < 0.3  # only the seeded noise apart
    assert np.allclose(ds.gt_world_T_imu[0], np.eye(4))
    # the reference landmarks reproject near their measured pixels
    ids, px = ds.observations.frame(10)
    err = np.abs(ds.camera.project(ds.gt_world_T_imu[10], ds.gt_landmarks[ids]) - px)
    assert np.median(err) < 2.0
    assert check_extrinsic(ds).yaw_rate_correlation > 0.9


def test_selection(small_drive):
    sel = small_drive.select(feature_stride=3, max_frames=50)
    assert sel.num_frames == 50 and np.all(sel.observations.landmark_ids % 3 == 0)
    ids, px = sel.observations.frame(10)
    full_ids, full_px = small_drive.observations.frame(10)
    keep = full_ids % 3 == 0
    assert np.array_equal(ids, full_ids[keep]) and np.allclose(px, full_px[keep])
    ranged = small_drive.select(frame_range=(20, 40))  # the world: the IMU at the new first frame
    world_T_new = small_drive.gt_world_T_imu[20]
    np.testing.assert_allclose(world_T_new @ ranged.gt_world_T_imu, small_drive.gt_world_T_imu[20:40], atol=1e-12)
    np.testing.assert_allclose(ranged.gt_landmarks @ world_T_new[:3, :3].T + world_T_new[:3, 3], small_drive.gt_landmarks,
                               atol=1e-9)
    assert np.array_equal(ranged.initial_world_T_imu, np.eye(4))
    with pytest.raises(DatasetError):
        small_drive.select(feature_stride=0)


@pytest.mark.parametrize("change, message", [
    ({"linear_velocity": "nan"}, "NaN"),
    ({"features": "nan"}, "NaN"),
    ({"time_stamps": "repeat"}, "strictly increasing"),
    ({"rotational_velocity": "short"}, "shape"),
    ({"cam_T_imu": None}, r"lacks key\(s\) cam_T_imu"),
    ({"b": np.array(-0.5)}, "baseline"),
])
def test_bad_files_are_one_line_errors(tmp_path, small_drive, change, message):
    key, value = next(iter(change.items()))
    arrays = course_arrays(small_drive)
    if isinstance(value, str) and value == "nan":
        arrays[key] = arrays[key].copy()
        if key == "features":
            arrays[key][:, 0, 0] = np.nan
        else:
            arrays[key][0, 5] = np.nan
    elif isinstance(value, str) and value == "repeat":
        arrays[key] = arrays[key].copy()
        arrays[key][0, 7] = arrays[key][0, 6]
    elif isinstance(value, str) and value == "short":
        arrays[key] = arrays[key][:, :-1]
    else:
        arrays[key] = value
        arrays = {k: v for k, v in arrays.items() if v is not None}
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(DatasetError, match=message) as info:
        datasets.load(path)
    assert "\n" not in str(info.value)


def test_not_a_dataset(tmp_path):
    text = tmp_path / "notes.npz"
    text.write_text("hello")
    with pytest.raises(DatasetError, match="not a readable .npz"):
        datasets.load(text)
    with pytest.raises(DatasetError, match="no such file or built-in"):
        datasets.load(tmp_path / "missing.npz")
    with pytest.raises(DatasetError, match="unsupported file type"):
        datasets.load(__file__)
