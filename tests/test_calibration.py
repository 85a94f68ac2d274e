"""`vislam calibrate`: leverages against a dense hat matrix, the robust scale, and recovery of the
known noise of synthetic drives."""

import dataclasses

import gtsam
import numpy as np
import pytest
import scipy.stats
from vislam.bench.cli import main
from vislam.core.datasets import synthetic
from vislam.core.estimation import NoiseModel
from vislam.smoothers.calibration import (
    GAUSSIAN_TAIL,
    MAD_TO_SIGMA,
    CalibrationConfig,
    _leverages,
    asymptotic_variance,
    calibrate,
    kernel_weights,
    robust_scale,
    unweighted,
)
from vislam.smoothers.config import ROBUST_KERNELS
from vislam.smoothers.factors import L, X


def test_leverages_equal_the_dense_hat_matrix():
    """``h = diag(A (A^T A)^-1 A^T)`` and ``r = -b`` from the sparse triplets, against the dense Jacobian."""
    rng = np.random.default_rng(0)
    g, values = gtsam.NonlinearFactorGraph(), gtsam.Values()
    g.add(gtsam.PriorFactorPose3(X(0), gtsam.Pose3(), gtsam.noiseModel.Isotropic.Sigma(6, 0.1)))
    values.insert(X(0), gtsam.Pose3())
    K = gtsam.Cal3_S2Stereo(500.0, 500.0, 0.0, 320.0, 240.0, 0.5)
    for k in range(1, 4):
        step = gtsam.Pose3(gtsam.Rot3.Rodrigues(*(0.01 * rng.normal(size=3))), np.array([1.0, 0.1, 0.0]))
        g.add(gtsam.BetweenFactorPose3(X(k - 1), X(k), step, gtsam.noiseModel.Diagonal.Sigmas(rng.uniform(0.05, 0.2, 6))))
        values.insert(X(k), gtsam.Pose3(gtsam.Rot3(), np.array([k * 1.1, 0.0, 0.0])))
    for j in range(5):
        point = np.array([rng.uniform(2, 6), rng.uniform(-2, 2), 10.0 + j])
        values.insert(L(j), point)
        for k in range(4):
            z = gtsam.StereoCamera(values.atPose3(X(k)), K).project(point)
            meas = gtsam.StereoPoint2(z.uL() + rng.normal(), z.uR() + rng.normal(), z.v() + rng.normal())
            g.add(gtsam.GenericStereoFactor3D(meas, gtsam.noiseModel.Isotropic.Sigma(3, 1.0), X(k), L(j), K))
    gfg = g.linearize(values)
    rows = 6 + 3 * 6 + 5 * 4 * 3
    r, h = _leverages(gfg, rows)
    A, b = gfg.jacobian()
    np.testing.assert_allclose(r, -b, atol=1e-12)
    np.testing.assert_allclose(h, np.diag(A @ np.linalg.solve(A.T @ A, A.T)), atol=1e-9)
    assert np.isclose(h.sum(), A.shape[1])  # the trace of the hat matrix: the number of unknowns


def test_robust_scale_ignores_outliers():
    t = np.random.default_rng(0).normal(size=20000)
    assert abs(robust_scale(t) - 1.0) < 0.02
    t[:1000] = 50.0  # 5% gross outliers: the RMS becomes 11
    assert abs(robust_scale(t) - 1.0) < 0.05 < np.sqrt(np.mean(t**2)) - 1.0


def test_robust_scale_is_continuous_in_the_data():
    """One of 1000 values moved by 2e-6 anywhere across the taper (2.4-3.6 MAD-scales) moves the scale by
    less than 1e-6 relative: its derivative there is about (w' x^2 + 2 w x) / sum(w t^2) ~ 0.02 per
    MAD-scale. The hard cut at 3 MAD-scales it replaced (the same check on it below) jumps by about
    (9 - 1) / 2n = 0.4%, and made `calibrate`'s iteration cycle."""
    t = np.random.default_rng(0).normal(size=1000)
    s = MAD_TO_SIGMA * np.median(np.abs(t))

    def hard_cut(v):
        return np.sqrt(np.mean(v[np.abs(v) <= 3.0 * s] ** 2))

    def step(scale, x):
        below, above = t.copy(), t.copy()
        below[0], above[0] = x * s - 1e-6, x * s + 1e-6  # (t[0] stays above the median: the MAD is the same)
        return abs(scale(above) / scale(below) - 1.0)

    assert max(step(robust_scale, x) for x in np.linspace(2.4, 3.6, 25)) < 1e-6
    assert step(hard_cut, 3.0) > 1e-3


# A drive whose velocity noise is large against what the cameras resolve per frame, so that every
# component keeps a redundancy of ~60% of the frames or more, and with a bias on every axis.
DENSITY = (0.1, 0.05, 0.05, 0.003, 0.003, 0.003)
BIAS = (0.05, 0.02, -0.02, 0.002, -0.002, 0.003)


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_calibration_recovers_the_noise_of_synthetic_drives(seed):
    """Each fitted variance within 4 standard errors of the truth: a variance estimated with redundancy
    ``r`` has a relative standard error ``sqrt(2 / r)`` (chi-square with r dof); 4 of them keep the 21
    checks (3 seeds x 7 components) from a false alarm with probability > 99.9%. The bias within 4
    standard errors of a mean, ``sqrt(q / (tau r))`` per second, on every axis but the forward speed's,
    which the fit leaves at its starting value (0; `test_the_forward_speeds_bias_is_left_to_the_scale_it_cannot_be_told_from`)."""
    cfg = synthetic.preset("default", seed=seed, frames=1000, landmarks_per_m=0.5, velocity_noise_density=DENSITY,
                           velocity_bias=BIAS)
    cal = calibrate([synthetic.generate(cfg)], NoiseModel(), CalibrationConfig())
    assert cal.converged and cal.windows_failed == 0
    true_q = np.square(DENSITY)
    components = ["q_px", "q_py", "q_pz", "q_rx", "q_ry", "q_rz"]
    r = np.array([cal.redundancy[c] for c in components])
    assert np.all(r > 400)
    q = np.array(cal.noise.process_noise)
    assert np.all(np.abs(q / true_q - 1) < 4 * np.sqrt(2 / r)), (q / true_q, r)
    assert abs(cal.noise.pixel_sigma - 1.0) < 4 * np.sqrt(1 / (2 * cal.redundancy["pixel"]))
    tau = 1.0 / cfg.rate_hz
    fitted = np.array(cal.noise.velocity_bias)
    assert fitted[0] == 0.0
    np.testing.assert_array_less(np.abs(fitted - BIAS)[1:], 4 * np.sqrt(true_q / (tau * r))[1:])
    # Gaussian pixels: Huber's asymptotic variance ~1.00 against Geman-McClure's ~1.17
    assert cal.robust_kernel == "huber", cal.kernel_variance


def lagging(ds, fraction, seed):
    """A tracker fault on a synthetic drive (`helpers.with_lag`): ``fraction`` of the frames repeated at
    random, every track through them lagging from then on."""
    from dataclasses import replace

    from helpers import with_lag

    rng = np.random.default_rng(seed)
    repeated = {int(k) for k in np.flatnonzero(rng.random(ds.num_frames) < fraction) if k > 0}
    return replace(ds, observations=with_lag(ds.observations, repeated))


@pytest.mark.parametrize("seed", [0] + [pytest.param(seed, marks=pytest.mark.slow) for seed in (1, 2)])
@pytest.mark.parametrize("outliers", [0.0, 0.02])
def test_huber_is_chosen_on_gaussian_pixels_and_gross_outliers(outliers, seed):
    """Gaussian pixels: Huber (V ~ 1.00 against Geman-McClure's ~1.17, which down-weights inliers).
    The generator's outliers (uniform pixels, 2% of the observations) lie mostly beyond the
    reprojection floor, where the gate rejects them: still Huber (V 0.98-0.99 against 1.09-1.17), and
    Huber's iSAM2 ATE is the better one there (default drive, seeds 0-4: mean 0.088 against 0.104 m)."""
    drive = synthetic.generate(synthetic.preset("small", seed=seed, outlier_fraction=outliers))
    cal = calibrate([drive], NoiseModel(), CalibrationConfig())
    assert cal.tail_components * GAUSSIAN_TAIL >= 10  # enough residuals for a choice
    assert cal.robust_kernel == "huber", cal.kernel_variance


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 1, 2])
def test_geman_mcclure_is_chosen_on_lagging_tracks(seed):
    """Tracks that lag, with 10% of the frames repeated (the course drives repeat 8-15%), make
    errors of a few pixels inside the floor, where Huber's constant pull costs: Geman-McClure, on the
    default drive (V 1.15-1.17 against 0.94-0.99; iSAM2's ATE goes from 8.7-11.9 m to 3.8-7.2 m).
    Known limit: on the 120-frame small drive with every 10th frame repeated, seed 1 gives Huber
    (1.01 against 1.13) although Geman-McClure's ATE is better there (1.50 against 2.73 m)."""
    drive = lagging(synthetic.generate(synthetic.preset("default", seed=seed)), 0.1, seed)
    cal = calibrate([drive], NoiseModel(), CalibrationConfig())
    assert cal.converged  # (with robust_scale's former hard cut, the iteration cycled: see its docstring)
    assert cal.robust_kernel == "geman-mcclure", cal.kernel_variance


def test_kernel_weights_match_gtsam():
    """Our closed forms of ``w`` and ``r w'`` against GTSAM's own ``mEstimator.weight`` and a central
    difference of it, inside and beyond the threshold."""
    k, r, h = 2.8, np.array([0.3, 1.5, 2.7, 2.9, 5.0, 30.0]), 1e-6
    for name, estimator in ROBUST_KERNELS.items():
        m = estimator.Create(k)
        w, r_dw = kernel_weights(name, r, k)
        np.testing.assert_allclose(w, [m.weight(x) for x in r], rtol=1e-12)
        numeric = r * np.array([(m.weight(x + h) - m.weight(x - h)) / (2 * h) for x in r])
        np.testing.assert_allclose(r_dw, numeric, rtol=1e-5, atol=1e-9)
    gauss = np.linalg.norm(np.random.default_rng(0).normal(size=(200000, 3)), axis=1)
    assert abs(asymptotic_variance(np.ones_like(gauss), np.zeros_like(gauss), gauss) - 1.0) < 0.01  # least squares


def test_unweighted_undoes_gtsams_huber_weight():
    """A Huber stereo factor's whitened residual, unweighted, equals the plain factor's (GTSAM's own
    whitening), inside and beyond the threshold."""
    K = gtsam.Cal3_S2Stereo(500.0, 500.0, 0.0, 320.0, 240.0, 0.5)
    values = gtsam.Values()
    values.insert(X(0), gtsam.Pose3())
    values.insert(L(0), np.array([1.0, 0.5, 10.0]))
    z = gtsam.StereoCamera(gtsam.Pose3(), K).project(values.atPoint3(L(0)))
    k = 2.8
    for offset in (0.5, 2.0, 6.0, 40.0):
        meas = gtsam.StereoPoint2(z.uL() + offset, z.uR() - 0.3 * offset, z.v() + 0.5 * offset)
        plain = gtsam.noiseModel.Isotropic.Sigma(3, 1.0)
        robust = gtsam.noiseModel.Robust.Create(gtsam.noiseModel.mEstimator.Huber.Create(k), plain)
        r = [-gtsam.GenericStereoFactor3D(meas, model, X(0), L(0), K).linearize(values).jacobian()[1] for model in (robust, plain)]
        np.testing.assert_allclose(unweighted(r[0], k), r[1], rtol=1e-9)
        assert (np.linalg.norm(r[1]) > k) == (np.linalg.norm(r[0]) < np.linalg.norm(r[1]))  # weighted only beyond k


@pytest.mark.slow
def test_a_wrong_starting_noise_ends_at_the_same_fit(small_drive):
    """The fit is a fixed point of the data, not of where it starts: from 10x off in every value, the
    values the data tell agree within one standard error of the fit itself (sqrt(2 / r) relative for a
    variance with redundancy r); those it cannot tell keep their starting values."""
    start = NoiseModel(process_noise=tuple(10 * v for v in NoiseModel().process_noise), pixel_sigma=3.0)
    a, b = (calibrate([small_drive], s, CalibrationConfig()) for s in (NoiseModel(), start))
    for i, c in enumerate(["q_px", "q_py", "q_pz", "q_rx", "q_ry", "q_rz"]):
        if a.identifiable[c] and b.identifiable[c]:
            assert abs(b.noise.process_noise[i] / a.noise.process_noise[i] - 1) < np.sqrt(2 / a.redundancy[c]), c
        for fit, s in ((a, NoiseModel()), (b, start)):
            if not fit.identifiable[c]:
                assert fit.noise.process_noise[i] == s.process_noise[i]
    assert sum(a.identifiable.values()) >= 5
    assert abs(b.noise.pixel_sigma / a.noise.pixel_sigma - 1) < np.sqrt(1 / (2 * a.redundancy["pixel"]))


def test_cli_calibrate_writes_a_config_that_run_takes(tmp_path, capsys):
    out = tmp_path / "noise.toml"
    code = main(["calibrate", "synthetic-small", "--out", str(out)])
    text = capsys.readouterr().out
    assert code == 0 and "pixel_sigma" in text and out.exists() and "converged" in text  # exit 1: did not converge
    assert main(["dump-config", "--config", str(out)]) == 0
    dumped = capsys.readouterr().out
    fitted = [line for line in out.read_text().splitlines() if line.startswith("pixel_sigma")][0]
    assert fitted in dumped
    assert 'robust_kernel = "huber"' in out.read_text() and "asymptotic variance" in text  # the kernel choice
    assert "q_px apart from a depth scale in each of 3 windows" in text  # 120 frames in windows of 40
    assert main(["calibrate", "synthetic-small", "--out", str(out), "--truth", str(out)]) == 2


@pytest.mark.parametrize("backend", ["deadreckon", "ekf", "isam2"])
def test_every_backend_integrates_the_velocities_less_the_bias(backend):
    """Noise-free velocities with a known bias: with ``velocity_bias`` set to it, every backend's
    trajectory is the truth; without it, dead reckoning drifts (so the check can fail). The EKF starts
    landmarks by the linearised triangulation, whose fixed point the noise-free truth is (the unscented
    one is a second-order term of the 1 px model away)."""
    import dataclasses

    from vislam.bench import config, runner
    from vislam.filters.ekf import EKFConfig

    cfg = synthetic.preset("small", frames=60, pixel_sigma=0.0, velocity_noise_density=(0.0,) * 6, velocity_bias=BIAS)
    drive = synthetic.generate(cfg)
    run = dataclasses.replace(config.RunConfig(), noise=NoiseModel(velocity_bias=BIAS),
                              ekf=EKFConfig(landmark_init="triangulation"))
    est = runner.run(drive, backend, run, progress=False).estimate
    err = np.linalg.norm(est.world_T_imu[:, :3, 3] - drive.gt_world_T_imu[:, :3, 3], axis=1).max()
    assert err < 1e-3
    if backend == "deadreckon":
        plain = runner.run(drive, backend, config.RunConfig(), progress=False).estimate
        assert np.linalg.norm(plain.world_T_imu[-1, :3, 3] - drive.gt_world_T_imu[-1, :3, 3]) > 0.1


@pytest.mark.parametrize("variance, kernel", [({"huber": 1.5, "geman-mcclure": 0.8}, "geman-mcclure"),
                                               ({"huber": 1.0, "geman-mcclure": 1.2}, "huber"), ({}, None)])
def test_bench_calibrate_applies_the_kernel_the_fit_chose(variance, kernel):
    """`vislam bench --calibrate` runs iSAM2 with the fit's kernel and its settings, and keeps the
    configured ones when the fit could not choose."""
    import dataclasses

    from vislam.bench import calibrate as bench_calibrate, config
    from vislam.smoothers.calibration import Calibration

    fitted = NoiseModel(pixel_sigma=0.7)
    result = Calibration(fitted, True, 3, {}, {}, kernel_variance=variance)
    base = dataclasses.replace(config.RunConfig(), isam2=dataclasses.replace(config.RunConfig().isam2, robust_kernel="geman-mcclure"))
    for cfg in (config.RunConfig(), base):
        applied = bench_calibrate.apply(cfg, result)
        assert applied.noise == fitted
        assert result.robust_kernel == kernel
        expected = cfg.isam2 if kernel is None else dataclasses.replace(cfg.isam2, **bench_calibrate.KERNEL_SETTINGS[kernel])
        assert applied.isam2 == expected


def test_the_real_preset_runs_its_kernel_with_that_kernels_settings():
    import dataclasses

    from vislam.bench import calibrate as bench_calibrate, config

    real = config.PRESETS["real"].isam2
    assert real == dataclasses.replace(config.ISAM2Config(), **bench_calibrate.KERNEL_SETTINGS[real.robust_kernel])


def test_the_fit_judges_kernels_at_the_smoothers_robust_threshold():
    from vislam.bench import calibrate as bench_calibrate, config

    cfg = config.resolve()
    assert bench_calibrate.settings(cfg).huber_k == cfg.isam2.robust_k
    wider = dataclasses.replace(cfg, isam2=dataclasses.replace(cfg.isam2, robust_k=4.0))
    assert bench_calibrate.settings(wider).huber_k == 4.0


def drifting_tracks(ds, step_px, seed, columns=(0, 1, 2, 3)):
    """A tracker that follows each point separately in each image: after a track's first sighting each
    of its pixel ``columns`` (of ``[uL, vL, uR, vR]``) wanders by its own random walk of ``step_px`` per
    sighting."""
    from dataclasses import replace

    rng = np.random.default_rng(seed)
    obs = ds.observations
    order = np.lexsort((obs.frames_of_rows(), obs.landmark_ids))
    first = np.r_[True, obs.landmark_ids[order][1:] != obs.landmark_ids[order][:-1]]
    steps = rng.normal(0.0, step_px, (order.size, len(columns)))
    steps[first] = 0.0
    walk = np.cumsum(steps, axis=0)
    walk -= walk[np.maximum.accumulate(np.where(first, np.arange(order.size), 0))]  # 0 at each track's first sighting
    pixels = obs.pixels.copy()
    pixels[order[:, None], list(columns)] += walk
    return replace(ds, observations=replace(obs, pixels=pixels))


def drifting_right_tracks(ds, step_px, seed):
    """A tracker that follows each point separately in the right image (the upstream KLT): after a
    track's first sighting, where the stereo match is made, its right-image point drifts along the
    epipolar line (uR) by a random walk of ``step_px`` per sighting. (On the upstream drives |vL - vR|
    grows by only ~0.1 px over 20 sightings, so a drift there is along the line, where the rectified
    geometry does not show it.)"""
    return drifting_tracks(ds, step_px, seed, columns=(2,))


@pytest.mark.parametrize("seed", [0] + [pytest.param(seed, marks=pytest.mark.slow) for seed in (1, 2)])
def test_the_right_image_keeps_its_weight_where_it_is_matched_in_every_frame_and_loses_it_where_it_drifts(seed):
    """The generator matches both images in every frame (iid pixel noise): the vision-only motion is best
    with the right image at full weight, and the one-standard-error rule keeps 1. A right track that
    drifts along the epipolar line by 1 px per sighting makes the later sightings' uR worth less: a
    larger ratio. (At 0.3 px per sighting the full weight still measures motion best on this drive.)"""
    from vislam.smoothers.calibration import select_right_sigma_ratio

    drive = synthetic.generate(synthetic.preset("small", seed=seed))
    matched = select_right_sigma_ratio([drive])
    assert matched.ratio == 1.0 and matched.steps >= 100, matched
    drifting = select_right_sigma_ratio([drifting_right_tracks(drive, 1.0, seed)])
    assert drifting.ratio > 1.0, drifting


def test_tracked_sightings_weigh_the_right_image_by_the_ratio():
    from vislam.core.datasets import synthetic as gen
    from vislam.smoothers import factors

    camera = gen.generate(gen.preset("small")).camera
    factory = factors.StereoFactory(camera, 0.5, robust_k=None, right_sigma_ratio=4.0)
    z = np.array([[600.0, 170.0, 580.0, 170.0]])
    first, later = factory.of_sightings([0], [3], z, tracked=False)[0], factory.of_sightings([1], [3], z, tracked=True)[0]
    assert np.allclose(first.noiseModel().sigmas(), 0.5 * np.array([1.0, 1.0, 2**-0.5]))
    assert np.allclose(later.noiseModel().sigmas(), 0.5 * np.array([1.0, 4.0, 2**-0.5]))


def test_the_smoother_weighs_every_sighting_after_a_landmarks_first_as_tracked():
    """On the small drive with ratio 4: of the stereo factors, exactly one per landmark variable (its
    first sighting) has the plain model; the others have uR's sigma four times the pixel sigma."""
    from vislam.core.datasets import synthetic as gen
    from vislam.core.estimation import frames
    from vislam.smoothers.config import ISAM2Config
    from vislam.smoothers.isam2 import ISAM2Smoother

    drive = gen.generate(gen.preset("small"))
    smoother = ISAM2Smoother(drive.camera, drive.initial_world_T_imu, NoiseModel(), ISAM2Config(right_sigma_ratio=4.0, fixed_lag=0))
    for frame in frames(drive):
        smoother.process(frame)
    stereo = [f for f in smoother._ledger.factors() if isinstance(f, gtsam.GenericStereoFactor3D)]  # the ISAM2 object's
    sigmas = [f.noiseModel().noise().sigmas()[1] for f in stereo]
    ratio = np.array(sigmas) / NoiseModel().pixel_sigma
    assert set(np.round(ratio, 9)) == {1.0, 4.0}
    assert np.count_nonzero(np.isclose(ratio, 1.0)) == smoother.stats["landmarks_added"]


def with_baseline(drive, factor):
    """``drive`` seen through a camera model whose baseline is ``factor`` times the data's (a stereo
    depth-scale error ``factor - 1``)."""
    return dataclasses.replace(drive, camera=dataclasses.replace(drive.camera, baseline=drive.camera.baseline * factor))


@pytest.mark.parametrize("seed", [0] + [pytest.param(seed, marks=pytest.mark.slow) for seed in (1, 2)])
def test_the_forward_speeds_bias_is_left_to_the_scale_it_cannot_be_told_from(seed):
    """The generator's small drive (a forward velocity bias ``b``) seen through a camera model whose
    baseline is 2% longer than the data's (a stereo depth-scale error ``s = 0.02``): the vision's motion is
    ``1 + s`` times the true one, the residual a velocity bias of ``b - s v`` leaves at speed ``v``. Fitting
    the forward speed's bias too, the fit finds that (``v`` the median speed); the default leaves it at 0.
    The lateral and vertical biases (0 in the drive) are near 0 either way. Each within 4 standard
    errors ``sqrt(q / (tau r))`` of the fitted value (the mean of ``r`` steps, as in
    `test_calibration_recovers_the_noise_of_synthetic_drives`: 4 keep the 15 checks of 3 seeds from a
    false alarm with probability > 99.9%)."""
    cfg = synthetic.preset("small", seed=seed)
    drive = synthetic.generate(cfg)
    long_baseline = with_baseline(drive, 1.02)
    speed, tau = float(np.median(drive.velocities[:, 0])), 1.0 / cfg.rate_hz

    def fitted(axes):
        cal = calibrate([long_baseline], NoiseModel(), CalibrationConfig(velocity_bias_axes=axes, fit_right_sigma_ratio=False))
        r = np.array([cal.redundancy[c] for c in ("q_px", "q_py", "q_pz")])
        return np.array(cal.noise.velocity_bias[:3]), np.sqrt(np.array(cal.noise.process_noise[:3]) / (tau * r))

    every, se = fitted((True,) * 6)
    expected = np.array([cfg.velocity_bias[0] - 0.02 * speed, 0.0, 0.0])
    np.testing.assert_array_less(np.abs(every - expected), 4 * se)
    default, se = fitted((False,) + (True,) * 5)
    assert default[0] == 0.0
    np.testing.assert_array_less(np.abs(default[1:]), 4 * se[1:])


def test_without_depth_scale_takes_each_windows_scale_out_and_ignores_outliers():
    """Noise-free residuals ``t = s_w x`` with a different ``s_w`` per window and two gross outliers in
    the first: the L1 fit finds each ``s_w`` exactly (the weighted median), so every other residual
    comes out 0 and each outlier keeps its excess, times ``sqrt(n / (n - 1))``. A window of two
    steps (too few) and steps at rest (``x = 0``) are left as they are."""
    from vislam.smoothers.calibration import without_depth_scale

    rng = np.random.default_rng(0)
    x = rng.uniform(1.0, 3.0, 25)
    window = np.repeat([0, 1, 2], [12, 11, 2])
    t = np.array([0.3, -0.1, 0.5])[window] * x
    t[[2, 7]] += [40.0, -25.0]
    x[20], t[20] = 0.0, 0.7
    out, fitted = without_depth_scale(t, x, window)
    assert fitted == 2
    expected = np.zeros(25)
    expected[[2, 7]] = np.array([40.0, -25.0]) * np.sqrt(12 / 11)
    expected[20], expected[23:] = 0.7, t[23:]
    np.testing.assert_allclose(out, expected, atol=1e-12)


@pytest.mark.parametrize("seed", [0] + [pytest.param(seed, marks=pytest.mark.slow) for seed in (1, 2)])
def test_the_forward_process_noise_is_fitted_apart_from_the_visions_depth_scale(seed):
    """The small drive seen through a baseline 2% longer than the data's (a depth-scale error, as in
    `test_the_forward_speeds_bias_is_left_to_the_scale_it_cannot_be_told_from`): with a depth scale per
    window, the fitted forward process noise is the velocities' own, within 4 standard errors
    ``sqrt(2 / r)`` of a variance with redundancy ``r`` (3 seeds: a false alarm below 0.1%, as in
    `test_calibration_recovers_the_noise_of_synthetic_drives`). Without it, the scale error is read as
    forward velocity noise and the fit lands beyond those bounds (the test of the test)."""
    cfg = synthetic.preset("small", seed=seed)
    drive = synthetic.generate(cfg)
    long_baseline = with_baseline(drive, 1.02)
    true_q = cfg.velocity_noise_density[0] ** 2

    def fitted(depth_scale):
        cal = calibrate([long_baseline], NoiseModel(), CalibrationConfig(forward_depth_scale=depth_scale, fit_right_sigma_ratio=False))
        assert cal.converged and cal.depth_scales == (cal.windows if depth_scale else 0)
        return cal.noise.process_noise[0] / true_q, 4 * np.sqrt(2 / cal.redundancy["q_px"])

    ratio, bound = fitted(True)
    assert abs(ratio - 1) < bound, (ratio, bound)
    ratio, bound = fitted(False)
    assert ratio - 1 > bound, (ratio, bound)


DRIFT_SEEDS = (0, 1, 2)


@pytest.mark.parametrize("seed", DRIFT_SEEDS)
def test_the_tracks_drift_is_measured_from_the_epipolar_constraint(seed):
    """The default drive (1 px white noise) with each image's tracks wandering by 0.3 px per sighting:
    the fitted rate is within ``t`` of its jackknife standard errors of 0.09 px^2, ``t`` the two-sided
    0.1% quantile of Student's t with the jackknife's 9 degrees of freedom (4.78; over seeds 100-139
    the errors in jackknife standard errors spread by 1.34, not 1, so the bound is 3.6 of their spreads:
    a false alarm below 0.1% over the seeds), and the cut falls where ``q a`` passes 1 px^2, after ``1 / 0.09 = 11``
    sightings, give or take what those bounds move it. Test of the test: a tracker half as unsteady
    (0.15 px per sighting, ``q / 4``) lies outside them."""
    from vislam.smoothers.calibration import DRIFT_GROUPS, track_drift

    t = scipy.stats.t.ppf(1 - 0.001 / 2, DRIFT_GROUPS - 1)
    drive = synthetic.generate(synthetic.preset("default", seed=seed))
    q = 0.3**2
    drift = track_drift([drifting_tracks(drive, 0.3, seed)])
    assert drift.detected and abs(drift.rate - q) <= t * drift.standard_error, drift
    assert abs(drift.rate - q / 4) > t * drift.standard_error, drift
    low, high = (round(1.0 / (q + s * t * drift.standard_error)) for s in (1, -1))
    assert low <= drift.cut_after(1.0) <= high, (drift, low, high)


def test_the_drifts_standard_error_covers_its_error_over_seeds():
    """Over seeds 0-19 of the drive above, ``z = (rate - q) / standard_error``: were the jackknife exact, each
    ``z`` would be Student's t with 9 degrees of freedom, so ``mean(z^2)`` a mean of 20 F(1, 9) draws, and it
    must lie below that mean's 0.1% upper quantile (by Monte Carlo: 4.17; ``mean(z^2)`` is 1.13). Test of
    the test: standard errors half as large (an error claimed 2x too small) fail it (4.5)."""
    from vislam.smoothers.calibration import DRIFT_GROUPS, track_drift

    q, n = 0.3**2, 20
    z = []
    for seed in range(n):
        drift = track_drift([drifting_tracks(synthetic.generate(synthetic.preset("default", seed=seed)), 0.3, seed)])
        z.append((drift.rate - q) / drift.standard_error)
    z2 = float(np.mean(np.square(z)))
    draws = scipy.stats.f.rvs(1, DRIFT_GROUPS - 1, size=(100_000, n), random_state=np.random.default_rng(0))
    bound = float(np.quantile(draws.mean(axis=1), 0.999))
    assert z2 <= bound, (z2, bound, z)
    assert 4.0 * z2 > bound, (z2, bound)


@pytest.mark.parametrize("seed", DRIFT_SEEDS)
def test_tracks_matched_in_every_frame_show_no_drift(seed):
    """The generator measures every sighting afresh (iid noise): no drift is detected and nothing is cut
    (a false alarm has probability 0.1% per drive, `DRIFT_FALSE_ALARM`); nor on KITTI's tracks, whose
    left and right rows are the same (vL = vR)."""
    from vislam.core.datasets import kitti_vo
    from vislam.smoothers.calibration import track_drift

    drift = track_drift([synthetic.generate(synthetic.preset("default", seed=seed))])
    assert not drift.detected and drift.cut_after(1.0) is None, drift
    if seed == 0:
        kitti = track_drift([kitti_vo.load()])
        assert not kitti.detected and kitti.cut_after(1.0) is None, kitti


def test_the_smoother_cuts_each_track_after_its_sightings():
    """With ``max_track_sightings = 5`` on the small drive: every landmark variable has at most 5 stereo
    factors, each cut starts one new variable whose first factor has the plain model (a first sighting),
    and the estimate has one point per landmark id. Without the setting nothing is cut."""
    from vislam.core.datasets import synthetic as gen
    from vislam.core.estimation import frames
    from vislam.smoothers.config import ISAM2Config
    from vislam.smoothers.isam2 import ISAM2Smoother

    drive = gen.generate(gen.preset("small"))
    runs = {}
    for cut in (None, 5):
        smoother = ISAM2Smoother(drive.camera, drive.initial_world_T_imu, NoiseModel(),
                                 ISAM2Config(right_sigma_ratio=4.0, fixed_lag=0, max_track_sightings=cut))
        for frame in frames(drive):
            smoother.process(frame)
        runs[cut] = smoother, smoother.result()
    def sightings(smoother):  # landmark variable -> sigma of uR / pixel sigma of each of its stereo factors
        out = {}
        for f in smoother._ledger.factors():
            if isinstance(f, gtsam.GenericStereoFactor3D):
                out.setdefault(gtsam.Symbol(f.keys()[1]).index(), []).append(f.noiseModel().noise().sigmas()[1] / NoiseModel().pixel_sigma)
        return out

    whole, (smoother, estimate) = sightings(runs[None][0]), runs[5]
    per_variable = sightings(smoother)
    assert max(map(len, whole.values())) > 5 and runs[None][0].stats["tracks_cut"] == 0
    assert max(map(len, per_variable.values())) == 5
    assert all(np.isclose(v[0], 1.0) and np.allclose(v[1:], 4.0) for v in per_variable.values())
    landmarks = {smoother._landmark_of.get(var, var) for var in per_variable}
    assert len(per_variable) == smoother.stats["landmarks_added"]
    assert smoother.stats["tracks_cut"] == len(per_variable) - len(landmarks) > 0
    assert np.array_equal(estimate.landmark_ids, runs[None][1].landmark_ids)
