"""Reading and writing the course `.npz` files without ever holding the dense features array.

A dense ``features`` array (4, M, T) is mostly -1 (10.npz: 1.3 GB for ~200k observations), so
it is streamed from the zip member in chunks and kept as sparse observations only.
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from vislam.core.datasets.base import DatasetError, Observations

_CHUNK_BYTES = 1 << 24  # 16 MiB of the features member at a time


def open_npz(path: Path) -> tuple[zipfile.ZipFile, dict[str, str]]:
    """The zip and its members by array name (``features`` -> ``features.npy``)."""
    try:
        zf = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        raise DatasetError(f"{path}: not a readable .npz archive ({exc.__class__.__name__})") from None
    members = {n[:-4]: n for n in zf.namelist() if n.endswith(".npy")}
    return zf, members


def read_array(zf: zipfile.ZipFile, member: str) -> np.ndarray:
    with zf.open(member) as fp:
        try:
            return np.lib.format.read_array(fp, allow_pickle=False)
        except ValueError as exc:
            raise DatasetError(f"array '{member[:-4]}' cannot be read: {exc}") from None


def _read_header(fp):
    try:
        version = np.lib.format.read_magic(fp)
        reader = np.lib.format.read_array_header_1_0 if version == (1, 0) else np.lib.format.read_array_header_2_0
        shape, fortran, dtype = reader(fp)
    except ValueError as exc:
        raise DatasetError(f"features array cannot be read: {exc}") from None
    return shape, fortran, dtype


def read_sparse_features(zf: zipfile.ZipFile, member: str) -> tuple[tuple[int, int, int], Observations]:
    """Stream a (4, M, T) features member into sparse observations; returns ``((4, M, T), obs)``."""
    with zf.open(member) as fp:
        shape, fortran, dtype = _read_header(fp)
        if len(shape) != 3 or shape[0] != 4:
            raise DatasetError(f"'features' has shape {shape}, expected (4, M, T)")
        if dtype.hasobject or not np.issubdtype(dtype, np.number):
            raise DatasetError(f"'features' is not numeric (dtype {dtype})")
        total = int(np.prod(shape))
        per_chunk = max(1, _CHUNK_BYTES // dtype.itemsize)
        flat_idx, values, offset = [], [], 0
        while offset < total:
            n = min(per_chunk, total - offset)
            buf = fp.read(n * dtype.itemsize)
            if len(buf) != n * dtype.itemsize:
                raise DatasetError("'features' is truncated")
            chunk = np.frombuffer(buf, dtype=dtype)
            hit = np.flatnonzero(chunk != -1)  # NaN != -1, so NaN is kept and caught by validation
            flat_idx.append(hit + offset)
            values.append(chunk[hit].astype(float))
            offset += n
    _, M, T = shape
    flat = np.concatenate(flat_idx)
    vals = np.concatenate(values)
    comp, lm, frame = np.unravel_index(flat, shape, order="F" if fortran else "C")
    key = frame.astype(np.int64) * M + lm  # one observation per (frame, landmark)
    keys, row = np.unique(key, return_inverse=True)
    pixels = np.full((keys.size, 4), -1.0)
    pixels[row, comp] = vals
    return (4, M, T), Observations.from_triplets(T, keys // M, keys % M, pixels)


def dense_features(obs: Observations, num_landmarks: int, lm_slice: slice) -> np.ndarray:
    """The dense ``(4, len(lm_slice), T)`` block of features for a range of landmark ids (-1 = missing)."""
    T = obs.frame_ptr.size - 1
    lo, hi = lm_slice.start, min(lm_slice.stop, num_landmarks)
    out = np.full((4, hi - lo, T), -1.0)
    rows = (obs.landmark_ids >= lo) & (obs.landmark_ids < hi)
    frames = obs.frames_of_rows()[rows]
    out[:, obs.landmark_ids[rows] - lo, frames] = obs.pixels[rows].T
    return out


def write_npz(path: Path, arrays: dict[str, np.ndarray], obs: Observations, num_landmarks: int) -> None:
    """Write an uncompressed-arrays, deflated `.npz` with ``features`` streamed from ``obs``.

    The features member is written in C order, a block of landmark ids at a time per component,
    so memory stays bounded by one block whatever M x T is.
    """
    T = obs.frame_ptr.size - 1
    shape = (4, num_landmarks, T)
    block = max(1, (_CHUNK_BYTES // 8) // max(T, 1))
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_DEFLATED, compresslevel=1, allowZip64=True) as zf:
        for name, array in arrays.items():
            with zf.open(name + ".npy", "w", force_zip64=True) as fp:
                np.lib.format.write_array(fp, np.asarray(array), allow_pickle=False)
        with zf.open("features.npy", "w", force_zip64=True) as fp:
            header = {"descr": np.lib.format.dtype_to_descr(np.dtype(float)), "fortran_order": False, "shape": shape}
            np.lib.format.write_array_header_2_0(fp, header)
            for c in range(4):
                for lo in range(0, num_landmarks, block):
                    fp.write(dense_features(obs, num_landmarks, slice(lo, lo + block))[c].tobytes())
