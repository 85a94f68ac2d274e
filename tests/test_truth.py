"""Ground-truth pose files: KITTI odometry and TUM formats, partial coverage, pick-up beside the data,
and one-line errors for bad files."""

import numpy as np
import pytest
from helpers import real_file
from vislam.bench import files, metrics
from vislam.bench.cli import main
from vislam.core import se3
from vislam.core.datasets import DatasetError, load, synthetic
from vislam.core.datasets.truth import attach
from vislam.core.estimation import Estimate


def kitti_lines(dataset, poses) -> str:
    """``cam0_0_T_cam0_k`` of IMU poses ``world_T_imu`` (world = IMU at frame 0), 12 numbers per line."""
    cam = dataset.camera
    cam0 = cam.cam_T_imu @ se3.inverse(poses[0]) @ poses @ cam.imu_T_cam
    return "\n".join(" ".join(f"{v:.12e}" for v in T[:3].ravel()) for T in cam0) + "\n"


def test_kitti_poses_become_world_T_imu_and_may_cover_the_first_frames(tmp_path, small_drive):
    path = tmp_path / "poses.txt"
    path.write_text(kitti_lines(small_drive, small_drive.gt_world_T_imu[:100]))
    ds = attach(small_drive, path)
    assert np.array_equal(ds.gt_frames, np.arange(100))
    np.testing.assert_allclose(ds.gt_world_T_imu, small_drive.gt_world_T_imu[:100], atol=1e-9)
    assert ds.truth == "ground truth: KITTI poses (poses.txt), 100 of 120 frames"
    assert ds.statistics()["ground_truth"] == ds.truth


def test_tum_poses_are_matched_by_timestamp_and_start_at_the_first_imu_pose(tmp_path, small_drive):
    G = se3.exp(np.array([5.0, -2.0, 1.0, 0.1, -0.2, 0.3]))  # the truth in some other world frame
    every_other = np.arange(0, small_drive.num_frames, 2)
    path = tmp_path / "truth.tum"
    files.write_tum(path, small_drive.timestamps[every_other] + 0.004, G @ small_drive.gt_world_T_imu[every_other])
    ds = attach(small_drive, path)
    assert np.array_equal(ds.gt_frames, every_other)
    np.testing.assert_allclose(ds.gt_world_T_imu, small_drive.gt_world_T_imu[every_other], atol=1e-7)
    assert "TUM poses" in ds.truth and "60 of 120 frames" in ds.truth


def test_truth_beside_the_file_is_picked_up_and_scores_the_covered_frames(tmp_path, small_drive):
    data = tmp_path / "drive.npz"
    synthetic.save(small_drive, data)
    (tmp_path / "drive_gt_poses.txt").write_text(kitti_lines(small_drive, small_drive.gt_world_T_imu[:90]))
    ds = load(data)
    assert ds.gt_frames.size == 90 and "drive_gt_poses.txt" in ds.truth
    assert np.array_equal(ds.initial_world_T_imu, np.eye(4))  # the truth does not start the estimators
    assert metrics.truth_metrics(ds, perfect(small_drive))["ate_m"] < 1e-8
    sub = load(data, frame_range=(80, 120))
    assert np.array_equal(sub.gt_frames, np.arange(10)) and "10 of 40 frames" in sub.truth


def perfect(drive, error_at_1: float = 0.0):
    """An `Estimate` that is the truth (covariance 1e-4 I) but for an x error at frame 1."""
    poses = drive.gt_world_T_imu.copy()
    poses[1, 0, 3] += error_at_1
    return Estimate(world_T_imu=poses, landmark_ids=np.zeros(0, int), landmarks=np.zeros((0, 3)),
                    pose_cov=np.tile(1e-4 * np.eye(6), (len(poses), 1, 1)))


def test_truth_metrics_use_the_frames_the_truth_covers(tmp_path, small_drive):
    """A sparse truth that does not start at frame 0 and lives in another world frame: the estimate
    that is the truth scores zero ATE wherever the truth does not see its one error (frame 1), and
    the world-dependent scores (NEES, rotation error) are left out."""
    G = se3.exp(np.array([5.0, -2.0, 1.0, 0.1, -0.2, 0.3]))
    covered = np.arange(2, small_drive.num_frames, 3)
    path = tmp_path / "sparse.tum"
    files.write_tum(path, small_drive.timestamps[covered], G @ small_drive.gt_world_T_imu[covered])
    scores = metrics.truth_metrics(attach(small_drive, path), perfect(small_drive, 0.1))
    assert scores["ate_m"] < 1e-7 and scores["ate_se3_m"] < 1e-7 and "nees_mean" not in scores
    every = metrics.truth_metrics(small_drive, perfect(small_drive, 0.1))  # frame 1 counted: the error shows
    assert every["ate_se3_m"] > 0.1 / np.sqrt(small_drive.num_frames) / 2 and every["nees_mean"] > 0


def test_a_frame_range_scores_in_the_world_of_its_first_frame(noise_free_drive):
    """Dead reckoning of exact velocities from frame 30 on starts at the identity and is the truth:
    unaligned, its poses and the re-expressed truth agree (NEES, rotation error ~0)."""
    from vislam.bench import config, runner

    ranged = noise_free_drive.select(frame_range=(30, 90))
    est = runner.run(ranged, "deadreckon", config.RunConfig(), progress=False).estimate
    scores = metrics.truth_metrics(ranged, est)
    assert scores["ate_m"] < 1e-6 and scores["nees_mean"] < 1e-6 and scores["rotation_error_deg_median"] < 1e-4


BAD = {
    "not numbers": ("1 0 0 0 0 1 0 0 0 0 1 x\n", "not a row of numbers"),
    "wrong width": ("1 2 3 4 5\n", "5 numbers per line"),
    "ragged": ("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0\n", "3 numbers where the first line has 12"),
    "nan": ("1 0 0 0 0 1 0 0 0 0 1 nan\n", "NaN or inf"),
    "not a rotation": ("2 0 0 0 0 1 0 0 0 0 1 0\n", "not a rotation"),
    "too many poses": ("1 0 0 0 0 1 0 0 0 0 1 0\n" * 121, "121 poses but the data has 120 frames"),
    "no stamp matches": ("1000.0 0 0 0 0 0 0 1\n1000.1 0 0 0 0 0 0 1\n", "no timestamp lies within"),
    "bad quaternion": ("0.0 0 0 0 0 0 0 2\n", "norm 2"),
    "decreasing stamps": ("0.2 0 0 0 0 0 0 1\n0.1 0 0 0 0 0 0 1\n", "not strictly increasing"),
    "empty": ("# nothing\n", "no poses"),
}


@pytest.mark.parametrize("case", list(BAD))
def test_bad_truth_files_are_one_line_errors(tmp_path, small_drive, case):
    text, message = BAD[case]
    path = tmp_path / "bad.txt"
    path.write_text(text)
    with pytest.raises(DatasetError, match=message):
        attach(small_drive, path)


def test_cli_bad_truth_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys):
    bad = tmp_path / "bad.txt"
    bad.write_text("1 2 3\n")
    out = tmp_path / "out"
    code = main(["run", "synthetic-small", "--backend", "deadreckon", "--truth", str(bad), "--out", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and "3 numbers per line" in err and not out.exists()
    assert main(["datasets", "--check", "synthetic-small", "--truth", str(tmp_path / "missing.txt")]) == 2


def test_cli_run_scores_against_named_truth(tmp_path, capsys, small_drive):
    path = tmp_path / "truth.txt"
    path.write_text(kitti_lines(small_drive, small_drive.gt_world_T_imu))
    data = tmp_path / "small.npz"
    synthetic.save(small_drive, data)
    code = main(["run", str(data), "--backend", "deadreckon", "--truth", str(path), "--out", str(tmp_path / "o")])
    out = capsys.readouterr().out
    assert code == 0 and "against the ground truth: KITTI poses (truth.txt), 120 of 120 frames: ATE" in out


@pytest.mark.parametrize("stem, frames", [("0020", 1104), ("0027", 1106)])
def test_real_truth_is_in_the_imu_frame_of_frame_0(stem, frames):
    """The course files' KITTI poses, turned into ``world_T_imu``: 60 frames of dead reckoning (no
    fitting, no alignment) stay within 30% of the distance travelled (0027's velocity bias makes 16%);
    a wrong composition (camera axes for IMU axes) turns the path by 90 degrees, an error of ~140%."""
    real_file(f"{stem}_gt_poses.txt")
    ds = load(real_file(f"{stem}.npz"))
    assert ds.truth == f"ground truth: KITTI poses ({stem}_gt_poses.txt), 1101 of {frames} frames"
    pose, path = np.eye(4), []
    for k in range(1, 60):
        pose = pose @ se3.exp((ds.timestamps[k] - ds.timestamps[k - 1]) * ds.velocities[k - 1])
        path.append(pose[:3, 3])
    travelled = metrics.travelled(ds.gt_world_T_imu[:60])[-1]
    error = np.linalg.norm(np.array(path) - ds.gt_world_T_imu[1:60, :3, 3], axis=1).max()
    assert travelled > 10.0 and error < 0.3 * travelled, (travelled, error)
