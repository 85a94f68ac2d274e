"""Array sources a layout reads from: a `.npz` archive (features streamed) or a pickled `.npy` dict."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from vislam.core.datasets import npzio
from vislam.core.datasets.base import DatasetError, Observations


class NpzSource:
    """Named arrays of a `.npz`; ``features`` is read straight into sparse form."""

    def __init__(self, path: Path):
        self.path = path
        self._zip, self._members = npzio.open_npz(path)
        self.keys = frozenset(self._members)

    def get(self, key: str) -> np.ndarray:
        if key not in self._members:
            raise DatasetError(f"{self.path.name}: missing key '{key}'")
        return npzio.read_array(self._zip, self._members[key])

    def features(self) -> tuple[tuple[int, int, int], Observations]:
        if "features" not in self._members:
            raise DatasetError(f"{self.path.name}: missing key 'features'")
        return npzio.read_sparse_features(self._zip, self._members["features"])

    def close(self) -> None:
        self._zip.close()


class DictSource:
    """Named arrays of a dict (the 2025 release pickles one into a `.npy`)."""

    def __init__(self, path: Path, data: dict):
        self.path = path
        self._data = data
        self.keys = frozenset(k for k in data if isinstance(k, str))

    @classmethod
    def from_npy(cls, path: Path) -> "DictSource":
        try:
            # The 2025 release is a pickled dict; only load files you trust (pickle runs code).
            obj = np.load(path, allow_pickle=True)
        except (OSError, ValueError, EOFError) as exc:
            raise DatasetError(f"{path.name}: not a readable .npy file ({exc.__class__.__name__})") from None
        if obj.dtype != object or obj.shape != () or not isinstance(obj.item(), dict):
            raise DatasetError(f"{path.name}: expected a pickled dict of arrays (2025 layout), got an array {obj.shape}")
        return cls(path, obj.item())

    def get(self, key: str) -> np.ndarray:
        if key not in self._data:
            raise DatasetError(f"{self.path.name}: missing key '{key}'")
        return np.asarray(self._data[key])

    def features(self) -> tuple[tuple[int, int, int], Observations]:
        f = self.get("features")
        if f.ndim != 3 or f.shape[0] != 4 or not np.issubdtype(f.dtype, np.number):
            raise DatasetError(f"'features' has shape {f.shape}, expected (4, M, T)")
        lm, frame = np.nonzero(np.any(f != -1, axis=0))
        return f.shape, Observations.from_triplets(f.shape[2], frame, lm, f[:, lm, frame].T.astype(float))

    def close(self) -> None:
        pass


class MatSource(DictSource):
    """Named arrays of a MATLAB v5 ``.mat`` file (scipy's ``loadmat``); ``features`` from ``y_k_j``
    (4, T, M), frames first, as the upstream layout stores it."""

    def __init__(self, path: Path):
        from scipy import io

        try:
            data = io.loadmat(path)
        except (io.matlab.MatReadError, OSError, ValueError, NotImplementedError, TypeError) as exc:
            raise DatasetError(f"{path.name}: not a readable MATLAB v5 file ({exc.__class__.__name__}: {exc})") from None
        super().__init__(path, {k: v for k, v in data.items() if not k.startswith("__")})

    def features(self) -> tuple[tuple[int, int, int], Observations]:
        y = self.get("y_k_j")
        if y.ndim != 3 or y.shape[0] != 4 or not np.issubdtype(y.dtype, np.number):
            raise DatasetError(f"'y_k_j' has shape {y.shape}, expected (4, T, M)")
        frame, lm = np.nonzero(np.any(y != -1, axis=0))
        return (4, y.shape[2], y.shape[1]), Observations.from_triplets(y.shape[1], frame, lm, y[:, frame, lm].T.astype(float))
