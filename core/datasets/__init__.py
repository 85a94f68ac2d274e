"""Dataset loading: one module per file layout behind `LAYOUTS`, built-in datasets behind `BUILTINS`.

`load` takes a path or a built-in name and returns a `Dataset`; every user-facing problem is a
`DatasetError` with a one-line message.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable

import numpy as np

from vislam.core.datasets import course2019, course2021, course2025, kitti_vo, repeats, synthetic, truth as truth_files, utias
from vislam.core.datasets.base import Dataset, DatasetError, Observations
from vislam.core.datasets.sources import DictSource, MatSource, NpzSource

# File layouts, by the release they come from. Each module has RELEASE, SIGNATURE (its required keys) and load(source).
LAYOUTS = {
    "2019/2020": course2019,
    "2021-24": course2021,
    "2025": course2025,
    "upstream": utias,
}

BUILTINS: dict[str, tuple[str, Callable[[], Dataset]]] = {
    "synthetic": ("seeded KITTI-like urban drive with ground truth (400 frames, 10 Hz)",
                  lambda: synthetic.generate(synthetic.preset("default"), name="synthetic")),
    "synthetic-small": ("the same generator, 120 frames (for tests)",
                        lambda: synthetic.generate(synthetic.preset("small"), name="synthetic-small")),
    "kitti00-vo": ("real KITTI 00 stereo tracks from the gtsam wheel, 135 frames, VO reference poses",
                   kitti_vo.load),
}

# Built-ins drawn by the generator (name -> `synthetic.PRESETS` key): a seed redraws them.
GENERATED = {"synthetic": "default", "synthetic-small": "small"}

__all__ = ["Dataset", "DatasetError", "Observations", "LAYOUTS", "BUILTINS", "GENERATED", "load"]


def detect_layout(keys: frozenset[str], name: str):
    """The layout whose required keys the file has; otherwise an error naming the closest layout's missing keys."""
    matches = [module for module in LAYOUTS.values() if module.SIGNATURE <= keys]
    if len(matches) == 1:
        return matches[0]
    if len(matches) > 1:
        raise DatasetError(f"{name}: keys fit several layouts ({', '.join(m.RELEASE for m in matches)})")
    closest = min(LAYOUTS.values(), key=lambda m: len(m.SIGNATURE - keys))
    missing = ", ".join(sorted(closest.SIGNATURE - keys))
    raise DatasetError(f"{name}: not a known layout; closest is {closest.RELEASE}, which lacks key(s) {missing}")


def open_source(path: Path) -> NpzSource | DictSource:
    """The arrays of a data file (a `.npz` is read lazily), or a `DatasetError` naming what is wrong."""
    if not path.is_file():
        raise DatasetError(f"no such file or built-in dataset: {path} (built-ins: {', '.join(BUILTINS)})")
    if path.suffix == ".npz":
        return NpzSource(path)
    if path.suffix == ".npy":
        return DictSource.from_npy(path)
    if path.suffix == ".mat":
        return MatSource(path)
    raise DatasetError(f"{path.name}: unsupported file type '{path.suffix}' (expected .npz, .npy or .mat)")


def check_layout(path: Path) -> str:
    """The release whose layout the file at ``path`` has, from its keys alone (cheap for a `.npz`)."""
    source = open_source(Path(path))
    try:
        return detect_layout(source.keys, Path(path).name).RELEASE
    finally:
        source.close()


def load(spec: str | Path, feature_stride: int = 1, max_frames: int | None = None,
         frame_range: tuple[int, int] | None = None, truth: str | Path | None = None, find_truth: bool = True,
         seed: int | None = None, repair_repeats: bool = False) -> Dataset:
    """Load a built-in dataset by name or a file of any supported layout, then select frames/features.
    ``seed`` redraws a generated built-in (`GENERATED`); it means nothing for a file.

    Ground truth: the pose file ``truth`` (KITTI or TUM, :mod:`vislam.core.datasets.truth`) if given, else
    ``<stem>_gt_poses.txt`` beside a data file if it exists (and ``find_truth``), else whatever the
    file itself carries.

    ``repair_repeats`` repairs the tracker's repeated frames (`vislam.core.datasets.repeats`);
    ``Dataset.repair`` then says what changed.
    """
    spec_str = str(spec)
    if seed is not None:
        if spec_str not in GENERATED:
            raise DatasetError(f"{spec_str}: a seed redraws only a generated dataset ({', '.join(GENERATED)})")
        dataset = synthetic.generate(synthetic.preset(GENERATED[spec_str], seed=seed), name=f"{spec_str}-seed{seed}")
    elif spec_str in BUILTINS:
        dataset = BUILTINS[spec_str][1]()
    else:
        path = Path(spec)
        source = open_source(path)
        try:
            dataset = detect_layout(source.keys, path.name).load(source)
        finally:
            source.close()
        if truth is None and find_truth:
            truth = truth_files.beside(path)
    repeated = dataset.observations.repeated_frames() if repair_repeats else None  # of the whole recording
    if truth is not None:
        dataset = truth_files.attach(dataset, Path(truth))
    if feature_stride != 1 or max_frames is not None or frame_range is not None:
        dataset = dataset.select(feature_stride, max_frames, frame_range)
    if repair_repeats:
        start = frame_range[0] if frame_range is not None else 0
        dataset = _repaired(dataset, repeated[start: start + dataset.num_frames])
    return dataset


def _repaired(dataset: Dataset, repeated) -> Dataset:
    """``dataset`` with its repeated frames repaired (`repeats.repair`); the tracks split off are new
    landmarks, with no known true position."""
    observations, repair = repeats.repair(dataset.observations, repeated, dataset.num_landmarks)
    count = max(dataset.num_landmarks, int(observations.landmark_ids.max(initial=-1)) + 1)
    landmarks = dataset.gt_landmarks
    if landmarks is not None and count > len(landmarks):
        landmarks = np.vstack([landmarks, np.full((count - len(landmarks), 3), np.nan)])
    return dataclasses.replace(dataset, observations=observations, repair=repair, num_landmarks=count, gt_landmarks=landmarks)
