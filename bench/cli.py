"""The `vislam` command line. User errors print one line on stderr and exit with code 2."""

from __future__ import annotations

import argparse
import dataclasses
import logging
import os
import re
import sys
from pathlib import Path

from vislam.bench.plugin import EstimatorFailed
from vislam.core.datasets import BUILTINS, GENERATED, LAYOUTS
from vislam.core.errors import UsageError, VislamError
from vislam.filters.ekf import LINEARISATIONS

EXIT_USER_ERROR = 2
BACKENDS = ("deadreckon", "ekf", "isam2", "batch")  # `vislam.bench.runner.BACKENDS`, without importing GTSAM to parse flags


class Parser(argparse.ArgumentParser):
    """argparse with every flag error on one line (``vislam run: error: ... (see vislam run --help)``), exit 2."""

    def error(self, message: str):
        self.exit(EXIT_USER_ERROR, f"{self.prog}: error: {message} (see {self.prog} --help)\n")


def positive_int(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a whole number, got {text!r}") from None
    if value < 1:
        raise argparse.ArgumentTypeError(f"expected a number >= 1, got {value}")
    return value


def _selection(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--feature-stride", type=positive_int, default=1, metavar="K", help="keep every K-th landmark id")
    parser.add_argument("--max-frames", type=positive_int, default=None, metavar="N", help="use at most N frames")
    parser.add_argument("--frame-range", type=frame_range, default=None, metavar="START:STOP",
                        help="use frames START to STOP-1 (before --max-frames)")
    parser.add_argument("--repair-repeated-frames", action="store_true",
                        help="repair the frames the feature tracker repeated (vislam datasets --check counts them): "
                             "drop the copied rows and split each track through them into landmarks of their own")
    _truth(parser)


def _estimator(parser, what: str) -> None:
    parser.add_argument("--estimator", default=None, metavar="MODULE:CLASS",
                        help=f"your own vislam.Estimator (MODULE:CLASS or path/to/file.py:CLASS), {what}")


def compare_file(text: str) -> tuple[str, Path]:
    label, sep, path = text.partition("=")
    if not sep or not re.fullmatch(r"[\w.+-]+", label) or not path:
        raise argparse.ArgumentTypeError(f"expected LABEL=FILE (a label of letters, digits, _ . + -), got {text!r}")
    return label, Path(path)


def _truth(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--truth", type=Path, default=None, metavar="FILE",
                        help="ground-truth poses, KITTI odometry or TUM format (default: <stem>_gt_poses.txt beside "
                             "DATA when it exists); used only to score")


def frame_range(text: str) -> tuple[int, int]:
    try:
        start, stop = (int(v) for v in text.split(":"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected START:STOP, got {text!r}") from None
    return start, stop


def _config(parser: argparse.ArgumentParser, linearisation: bool = True) -> None:
    parser.add_argument("--config", type=Path, default=None, metavar="FILE", help="TOML overrides ([noise], [ekf], [isam2], [batch])")
    parser.add_argument("--preset", default="default", help="base configuration: default (tuned on synthetic data), real or course")
    if linearisation:
        parser.add_argument("--linearisation", default=None, choices=LINEARISATIONS,
                            help="EKF SLAM linearisation (sets ekf.linearisation): the course's standard EKF, "
                                 "first-estimates Jacobians or the invariant error; the last two keep it consistent")


def build_parser() -> argparse.ArgumentParser:
    parser = Parser(prog="vislam", description="Stereo visual-inertial SLAM: SE(3) EKF and GTSAM iSAM2.")
    parser.add_argument("-v", "--verbose", action="store_true", help="log warnings and progress details")
    sub = parser.add_subparsers(dest="command", required=True)
    parser.commands = sub.choices  # name -> its parser, for errors found after parsing

    p = sub.add_parser("datasets", help="list built-in datasets and layouts, or check a dataset")
    p.add_argument("--check", metavar="DATA", help="load DATA, print its statistics and the extrinsic self-check")
    _truth(p)

    p = sub.add_parser("synth", help="write a synthetic drive with ground truth (2019/2020 layout)")
    p.add_argument("out", type=Path, metavar="OUT.npz")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--size", default="default", help="the generator's preset: small, default or large (the size of 10.npz)")
    p.add_argument("--frames", type=int, default=None, help="frames of the drive (at least 2)")
    p.add_argument("--outliers", type=float, default=None, metavar="FRACTION", help="fraction of outlier observations")

    p = sub.add_parser("dump-config", help="print the resolved configuration as TOML")
    _config(p)

    p = sub.add_parser("run", help="run one backend and write its trajectory, landmarks and run summary")
    p.add_argument("data", metavar="DATA", help="a dataset file or a built-in name")
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--backend", choices=BACKENDS)
    _estimator(which, "run in place of a backend")
    p.add_argument("--mode", default="slam", choices=["slam", "mapping", "deadreckon"], help="EKF mode (sets ekf.mode)")
    p.add_argument("--marginals", action="store_true",
                   help="isam2/batch: landmark marginal covariances in the CSV (100+ ms per landmark)")
    p.add_argument("--out", type=Path, default=Path("results/run"), metavar="DIR")
    _config(p)
    _selection(p)

    p = sub.add_parser("bench", help="dead reckoning, EKF and iSAM2 on each dataset: metrics, figures, report")
    p.add_argument("data", nargs="*", metavar="DATA", help="dataset files or built-in names (default: synthetic kitti00-vo)")
    p.add_argument("--out", type=Path, default=None, metavar="DIR", help="default results/<timestamp> (+ results/latest)")
    p.add_argument("--jobs", type=positive_int, default=1, metavar="N", help="runs in N parallel processes")
    p.add_argument("--calibrate", action="store_true",
                   help="fit the [noise] section (and iSAM2's kernel) of each dataset from its own data first (as vislam calibrate)")
    _estimator(p, "run beside the backends and compared with iSAM2 in place of vislam's EKF")
    p.add_argument("--compare", type=compare_file, action="append", default=[], metavar="LABEL=FILE",
                   help="another program's trajectory of the one DATA (TUM, world_T_imu, matched by timestamp), "
                        "scored as the backends under LABEL; repeatable")
    _config(p)
    _selection(p)

    p = sub.add_parser("calibrate", help="fit the [noise] section (process noise, pixel sigma, velocity bias) and iSAM2's kernel from the data alone")
    p.add_argument("data", nargs="+", metavar="DATA", help="dataset files or built-in names (pooled into one fit)")
    p.add_argument("--out", type=Path, required=True, metavar="FILE.toml", help="the fitted [noise] section and [isam2] kernel, for --config")
    p.add_argument("--window", type=positive_int, default=None, metavar="N", help="frames per window solve")
    p.add_argument("--no-velocity-bias", dest="velocity_bias", action="store_false",
                   help="do not fit a constant bias of the body velocities (fitted by default)")
    _config(p, linearisation=False)
    _selection(p)

    p = sub.add_parser("consistency", help="the EKF against iSAM2 on DATA (matched configuration), or with --runs "
                                           "the Monte Carlo NEES over seeds of the synthetic generator")
    p.add_argument("data", nargs="?", default="synthetic", metavar="DATA",
                   help="a dataset file or built-in name (default synthetic); with --runs, synthetic or synthetic-small")
    p.add_argument("--runs", type=positive_int, default=None, metavar="N",
                   help="Monte Carlo over N seeds (every linearisation, or the one of --linearisation); exit 1 when a mean ANEES "
                        "lies outside its bounds")
    _estimator(p, "checked in place of vislam's EKF (with --runs too)")
    _workers(p, "Monte Carlo's seeds")
    p.add_argument("--landmark-range", type=float, default=None, metavar="M",
                   help="landmarks are seen up to M m (default 60, the built-in drive's)")
    p.add_argument("--out", type=Path, default=Path("results/consistency"), metavar="DIR")
    _config(p)
    _selection(p)

    p = sub.add_parser("sweep", help="every combination of datasets, backends, seeds and config values in SPEC.toml, "
                                     "as Dask tasks; statistics over runs (summary.csv, report)")
    p.add_argument("spec", type=Path, metavar="SPEC.toml")
    p.add_argument("--out", type=Path, required=True, metavar="DIR",
                   help="results.jsonl (one line per finished task; a rerun resumes), summary.csv, report.md/html")
    _workers(p, "tasks")
    return parser


def _workers(parser: argparse.ArgumentParser, what: str) -> None:
    group = parser.add_mutually_exclusive_group()
    group.add_argument("--jobs", type=positive_int, default=1, metavar="N",
                       help=f"run the {what} on a local Dask cluster of N worker processes (1: here, in order)")
    group.add_argument("--scheduler", default=None, metavar="tcp://HOST:PORT",
                       help=f"run the {what} on the Dask cluster of this scheduler (dask scheduler / dask worker)")


def run_config(args):
    """The config the flags name: ``--preset``, then ``--config``, then ``--linearisation`` where the command has it."""
    from vislam.bench import config

    return config.resolve(args.config, args.preset, getattr(args, "linearisation", None))


def selection(args):
    from vislam.bench.runner import Selection

    return Selection(args.feature_stride, args.max_frames, args.frame_range, args.truth, args.repair_repeated_frames)


def cmd_datasets(args) -> int:
    from vislam.core import datasets
    from vislam.core.extrinsic_check import check_extrinsic

    if args.check is None:
        print("built-in datasets:")
        for name, (description, _) in BUILTINS.items():
            print(f"  {name:16s} {description}")
        print("file layouts:")
        for release, module in LAYOUTS.items():
            print(f"  {release:16s} keys: {', '.join(sorted(module.SIGNATURE))}")
        return 0
    dataset = datasets.load(args.check, truth=args.truth)
    for key, value in dataset.statistics().items():
        print(f"{key:30s} {value}")
    check = check_extrinsic(dataset)
    print(f"{'extrinsic check':30s} {check.summary()}")
    if dataset.repeated_frames:
        print(f"{'repeated frames':30s} WARNING: the tracker repeated {dataset.repeated_frames} frames and the tracks "
              "through them go on at other points; --repair-repeated-frames (run, bench, calibrate, consistency) repairs them")
    return 0


def cmd_synth(args) -> int:
    from vislam.core.datasets import synthetic
    from vislam.bench.files import staged_file

    if args.size not in synthetic.PRESETS:
        raise UsageError(f"--size: unknown synthetic preset '{args.size}' (presets: {', '.join(synthetic.PRESETS)})")
    overrides = {}
    if args.frames is not None:
        overrides["frames"] = args.frames
    if args.outliers is not None:
        overrides["outlier_fraction"] = args.outliers
    if args.out.suffix != ".npz":
        raise UsageError(f"output must end in .npz, got {args.out}")
    try:
        cfg = synthetic.preset(args.size, seed=args.seed, **overrides)
    except ValueError as exc:
        raise UsageError(str(exc)) from None
    dataset = synthetic.generate(cfg, name=args.out.stem)
    with staged_file(args.out) as tmp:
        synthetic.save(dataset, tmp)
    stats = dataset.statistics()
    print(f"wrote {args.out}: {stats['frames']} frames, {stats['landmarks']} landmarks, {stats['observations']} observations")
    return 0


def cmd_dump_config(args) -> int:
    from vislam.bench import config

    print(config.to_toml(run_config(args)), end="")
    return 0


def cmd_run(args) -> int:
    import numpy as np

    from vislam.bench import metrics, plugin, runner

    if args.estimator is not None:
        unused = [flag for flag, given in (("--mode", args.mode != "slam"), ("--marginals", args.marginals),
                                           ("--linearisation", args.linearisation is not None)) if given]
        if unused:
            raise UsageError(f"{', '.join(unused)}: settings of vislam's backends, not of --estimator")
    estimator = None if args.estimator is None else plugin.load(args.estimator)
    cfg = run_config(args)
    cfg = dataclasses.replace(cfg, ekf=dataclasses.replace(cfg.ekf, mode=args.mode))
    dataset = runner.load_selected(args.data, selection(args))
    marginal_ids = None
    if args.marginals and args.backend in ("isam2", "batch"):
        marginal_ids = np.unique(dataset.observations.landmark_ids)
    result = runner.run(dataset, args.backend or "plugin", cfg, marginal_ids=marginal_ids, estimator=estimator)
    runner.write(args.out, dataset, result, cfg)
    if result.failed:
        k = result.failed["frame"]
        print(f"vislam: error: {EstimatorFailed(result.label, **result.failed)} (what it returned for frames 0-{k - 1} "
              f"is in {args.out})", file=sys.stderr)
        return 1
    print(f"{result.label} on {dataset.name}: {dataset.num_frames} frames in {result.runtime_s:.2f} s "
          f"(median {runner.frame_ms(result.frame_seconds)['median']:.2f} ms/frame), results in {args.out}")
    if dataset.gt_world_T_imu is not None:
        scores = metrics.truth_metrics(dataset, result.estimate)
        print(f"against the {dataset.truth}: ATE {scores['ate_m']:.3f} m (4-DoF), {scores['ate_se3_m']:.3f} m (SE(3)), "
              f"ARMSE {scores['armse_m']:.3f} m over {scores['armse_frames']} frames"
              + (f", mean pose NEES {scores['nees_mean']:.3g}" if "nees_mean" in scores else ""))
    return 0


def cmd_bench(args) -> int:
    from vislam.bench import harness, report, runner

    for flag, given in (("--truth", args.truth is not None), ("--compare", bool(args.compare))):
        if given and len(args.data) != 1:
            raise UsageError(f"{flag} names a file of one dataset: give exactly one DATA with it")
    compare = dict(args.compare)
    if len(compare) != len(args.compare):
        raise UsageError("--compare: each LABEL once")
    if args.data:
        loaded = [runner.load_selected(spec, selection(args)) for spec in args.data]
    else:
        loaded = harness.default_datasets(selection(args))
    out = args.out or harness.default_out()
    summary = harness.bench(loaded, run_config(args), out, args.jobs, args.calibrate, args.preset, args.argv,
                            args.estimator, compare)
    if args.out is None:
        harness.link_latest(out)
    print(report.console_table(summary))
    print(f"report: {out / 'report.html'}\n")
    print(report.scoreboard_text(summary))
    failed = [(name, EstimatorFailed(label, **m["failed"])) for name, d in summary["datasets"].items()
              for label, m in d["backends"].items() if m.get("failed")]
    for name, failure in failed:
        print(f"vislam: error: {failure} (on {name}; the bench in {out} has its row marked failed)", file=sys.stderr)
    return 1 if failed else 0


def cmd_calibrate(args) -> int:
    from vislam.bench import calibrate, runner

    cfg = run_config(args)
    if args.truth is not None:
        raise UsageError("calibrate fits from the data alone: --truth is not used here")
    loaded = [runner.load_selected(spec, selection(args), find_truth=False) for spec in args.data]
    result = calibrate.fit(loaded, cfg.noise, calibrate.settings(cfg, args.window, args.velocity_bias))
    calibrate.write_toml(args.out, result, [d.name for d in loaded])
    print(calibrate.describe(result))
    print(f"wrote {args.out} (use it with --config)")
    return 0 if result.converged else 1


def check_one(args) -> int:
    """`vislam consistency DATA`: exit 0 when every check passes, 1 when one fails."""
    from vislam.bench import consistency, plugin, runner
    from vislam.bench.files import StagedDir

    estimator = None if args.estimator is None else plugin.load(args.estimator)
    cfg = run_config(args)
    dataset = runner.load_selected(args.data, selection(args))
    report, ekf, smoother = consistency.check(dataset, cfg, estimator)
    label = None if estimator is None else plugin.label(estimator)
    with StagedDir(args.out) as stage:
        consistency.write_check(stage, dataset.name, report, ekf, smoother, cfg, label)
    print(f"{label or f'{cfg.ekf.linearisation} EKF'} vs iSAM2 on {dataset.name}: {report}")
    print(f"report: {args.out / 'report.html'}")
    return 0 if report.passed else 1


def cmd_consistency(args) -> int:
    from vislam.bench import consistency
    from vislam.bench.files import StagedDir

    single = {"--truth": args.truth is not None, "--feature-stride": args.feature_stride != 1,
              "--max-frames": args.max_frames is not None, "--frame-range": args.frame_range is not None}
    monte_carlo = {"--jobs": args.jobs != 1, "--scheduler": args.scheduler is not None,
                   "--landmark-range": args.landmark_range is not None}
    unused = [flag for flag, given in (monte_carlo if args.runs is None else single).items() if given]
    if unused:
        raise UsageError(f"{', '.join(unused)}: " + ("only with --runs (the Monte Carlo)" if args.runs is None
                                                       else "not with --runs (the Monte Carlo draws the generator's drives)"))
    if args.estimator is not None and args.linearisation is not None:
        raise UsageError("--linearisation picks vislam's EKF, which --estimator replaces: give one of them")
    if args.runs is None:
        return check_one(args)
    if args.data not in GENERATED:
        raise UsageError(f"--runs draws the generator's drives: DATA must be {' or '.join(GENERATED)}, got {args.data}")
    if args.runs < 2:
        raise UsageError("--runs must be >= 2")
    if args.landmark_range is not None and not args.landmark_range > 1.0:
        raise UsageError(f"--landmark-range must be above 1 m, got {args.landmark_range}")
    cfg = run_config(args)
    from vislam.core.datasets import synthetic

    frames = synthetic.PRESETS[GENERATED[args.data]].frames
    variants = consistency.VARIANTS if args.linearisation is None else (args.linearisation,)
    mc = consistency.monte_carlo(cfg, args.runs, args.jobs, frames, variants, args.landmark_range,
                                 args.scheduler, estimator=args.estimator)
    with StagedDir(args.out) as stage:
        consistency.write_report(stage, mc, cfg)
    lo, hi = mc["bounds"]
    for name, s in mc["summary"].items():
        print(f"{name:10s} mean ANEES {s['anees_mean']:.2f} (95% bounds of the mean [{s['mean_bounds'][0]:.2f}, "
              f"{s['mean_bounds'][1]:.2f}]: {consistency.verdict(s)}), within one instant's bounds [{lo:.2f}, {hi:.2f}] "
              f"{100 * s['fraction_in_bounds']:.0f}% of the time")
    print(f"report: {args.out / 'report.html'}")
    return 0 if all(s["passed"] for s in mc["summary"].values()) else 1


def cmd_sweep(args) -> int:
    from vislam.bench import sweep

    spec = sweep.load_spec(args.spec)
    counts = sweep.sweep(spec, args.out, args.jobs, args.scheduler)
    print(f"{counts['tasks']} tasks: {counts['ran']} ran, {counts['skipped']} finished before, {counts['failed']} failed")
    print(f"report: {args.out / 'report.html'}")
    return 1 if counts["failed"] else 0


COMMANDS = {"datasets": cmd_datasets, "synth": cmd_synth, "dump-config": cmd_dump_config, "run": cmd_run, "bench": cmd_bench,
            "calibrate": cmd_calibrate, "consistency": cmd_consistency, "sweep": cmd_sweep}


def main(argv: list[str] | None = None) -> int:
    """The exit code of one command: 0 done, 1 a check or fit that did not pass or a user's estimator that
    raised (one line), 2 a user error (one line)."""
    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        args.argv = list(sys.argv[1:] if argv is None else argv)  # for the provenance a bench records
    except SystemExit as exc:  # --help (0) or a flag error argparse has reported (2)
        return int(exc.code or 0)
    logging.basicConfig(level=logging.INFO if args.verbose else logging.WARNING, format="vislam: %(message)s")
    # Dask's own loggers say INFO about every worker start and stop; read from the environment when
    # distributed is first imported (here and in the workers), unless the user set it.
    os.environ.setdefault("DASK_LOGGING__DISTRIBUTED", "info" if args.verbose else "warning")
    try:
        return COMMANDS[args.command](args)
    except UsageError as exc:  # flags that do not fit together: argparse reports it with the command's usage
        try:
            parser.commands[args.command].error(str(exc))
        except SystemExit as stop:
            return int(stop.code)
    except VislamError as exc:
        print(f"vislam: error: {exc}", file=sys.stderr)
        return EXIT_USER_ERROR
    except EstimatorFailed as exc:  # a user's estimator that raised and left nothing to keep
        print(f"vislam: error: {exc} (nothing written)", file=sys.stderr)
        return 1
    except OSError as exc:  # an unwritable --out, a file vanishing mid-read
        print(f"vislam: error: {exc.strerror or exc}: {exc.filename or ''}".rstrip(": "), file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print("vislam: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
