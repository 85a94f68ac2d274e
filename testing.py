"""Consistency of your own estimator with vislam's reference smoother, for your own pytest.

    import vislam
    from vislam.testing import assert_consistent

    from my_filter import MyEKF           # a vislam.Estimator: MyEKF(camera, world_T_imu0, noise)


    def test_my_ekf_stays_consistent_with_the_smoother():
        assert_consistent(MyEKF, "synthetic-small", noise=vislam.NoiseModel())

`check_consistency` runs the estimator (a class following `vislam.Estimator`, or the `vislam.Estimate`
it already returned) and iSAM2 over the same data with the same noise, in the matched configuration
of `vislam.bench.consistency.matched`, and returns the `ConsistencyReport` of every check with its
figure. `assert_consistent` fails with every check that failed. The limits are `Limits`, derived in
`vislam.bench.consistency` (and docs/method.md); a check the estimate cannot feed (no pose or
landmark covariances) is a failure that says so, never a pass.
"""

from __future__ import annotations

import dataclasses

from vislam.bench import config as config_mod
from vislam.bench import consistency
from vislam.bench.consistency import ConsistencyReport, Limits
from vislam.core import datasets
from vislam.core.estimation import NoiseModel

__all__ = ["check_consistency", "assert_consistent", "Limits", "ConsistencyReport"]


def check_consistency(estimator, dataset="synthetic-small", noise: NoiseModel | None = None,
                      limits: Limits = Limits(), config: config_mod.RunConfig | None = None) -> ConsistencyReport:
    """Every check of ``estimator`` against iSAM2 on ``dataset`` (a `vislam.Dataset`, a file or a built-in
    name). ``estimator``: a class built as ``estimator(dataset.camera, dataset.initial_world_T_imu, noise)``
    and fed every frame, or a finished `vislam.Estimate` (made with ``noise``). ``noise`` (default: that of
    ``config``, else `vislam.NoiseModel()`) is the smoother's noise model too; ``config``: the rest of
    the smoother's settings (default: the ``default`` preset)."""
    data = dataset if isinstance(dataset, datasets.Dataset) else datasets.load(dataset)
    cfg = config_mod.resolve() if config is None else config
    if noise is not None:
        cfg = dataclasses.replace(cfg, noise=noise)
    return consistency.check(data, cfg, estimator, limits)[0]


def assert_consistent(estimator, dataset="synthetic-small", noise: NoiseModel | None = None,
                      limits: Limits = Limits(), config: config_mod.RunConfig | None = None) -> ConsistencyReport:
    """`check_consistency`, raising ``AssertionError`` with every failed check and its figure."""
    report = check_consistency(estimator, dataset, noise, limits, config)
    if not report.passed:
        raise AssertionError(f"{len(report.failures)} consistency check(s) failed:\n  " + "\n  ".join(report.failures))
    return report
