"""UTD-MHAD (Kinect v1) and UTD Kinect-V2 depth files: MATLAB v5 or v7.3 (HDF5), sniffed."""

from __future__ import annotations

import re
from pathlib import Path

import numpy as np

from .errors import DataFormatError

NAME = re.compile(r"^a(\d+)_s(\d+)_t(\d+)_(depth(?:_K2)?)\.mat$", re.IGNORECASE)
DEPTH_VARS = ("d_depth", "depth_K2")
HDF5_MAGIC = b"\x89HDF\r\n\x1a\n"


def parse_name(path: str | Path) -> tuple[int, int, int]:
    """(action, subject, trial) from ``aA_sS_tT_depth[_K2].mat``, all 1-based."""
    m = NAME.match(Path(path).name)
    if not m:
        raise DataFormatError(path, "file name does not match aA_sS_tT_depth.mat / aA_sS_tT_depth_K2.mat")
    return int(m[1]), int(m[2]), int(m[3])


def mat_version(path: Path) -> str:
    """'v5' or 'v7.3' from the 128-byte MAT header (v7.3 files are HDF5 with a MAT preamble)."""
    with open(path, "rb") as f:
        head = f.read(520)
    if len(head) >= 8 and (head[:8] == HDF5_MAGIC or head[512:520] == HDF5_MAGIC):
        return "v7.3"
    if len(head) < 128 or not head.startswith(b"MATLAB 5.0 MAT-file"):
        raise DataFormatError(path, f"not a MATLAB MAT-file (header {head[:20]!r})")
    return "v5"


def read_depth_mat(path: str | Path, variable: str | None = None) -> np.ndarray:
    """Depth video as (F, H, W) uint16 millimetres.

    MAT v5 stores rows x cols x frames; v7.3 (HDF5) stores MATLAB arrays transposed, i.e.
    frames x cols x rows, so both are brought to (F, H, W). ``variable`` defaults to whichever
    of ``d_depth`` / ``depth_K2`` the file has.
    """
    path = Path(path)
    version = mat_version(path)
    names = (variable,) if variable else DEPTH_VARS
    if version == "v5":
        import scipy.io

        try:
            mat = scipy.io.loadmat(path, variable_names=list(names))
        except Exception as exc:
            raise DataFormatError(path, f"corrupt MAT v5 file: {exc}") from exc
        found = [n for n in names if n in mat]
        if not found:
            raise DataFormatError(path, f"no variable {' or '.join(names)} (file has {_v5_names(path)})")
        arr = np.asarray(mat[found[0]])
        if arr.ndim == 2:
            arr = arr[:, :, None]
        if arr.ndim != 3:
            raise DataFormatError(path, f"{found[0]} has shape {arr.shape}, expected (H, W, F)")
        vol = np.moveaxis(arr, 2, 0)
    else:
        import h5py

        try:
            with h5py.File(path, "r") as f:
                found = [n for n in names if n in f]
                if not found:
                    raise DataFormatError(path, f"no variable {' or '.join(names)} (file has {sorted(f)})")
                arr = _bounded_read(path, f[found[0]])
        except OSError as exc:
            raise DataFormatError(path, f"corrupt MAT v7.3 (HDF5) file: {exc}") from exc
        if arr.ndim == 2:
            arr = arr[None]
        if arr.ndim != 3:
            raise DataFormatError(path, f"{found[0]} has shape {arr.shape}, expected (F, W, H) in HDF5")
        vol = np.transpose(arr, (0, 2, 1))
    if np.issubdtype(vol.dtype, np.floating):
        vol = np.clip(np.rint(np.nan_to_num(vol)), 0, 65535)
    return np.ascontiguousarray(vol, dtype=np.uint16)


#: The most one recording may decode to: a file declaring more is refused before any allocation.
MAX_SAMPLE_BYTES = 4 * 2**30


def _bounded_read(path: Path, ds) -> np.ndarray:
    """An HDF5 dataset read only when its declared size is plausible for the bytes it really holds."""
    from snnstudy.hdf5 import check_dataset

    try:
        check_dataset(path, ds, MAX_SAMPLE_BYTES)
    except ValueError as exc:
        raise DataFormatError(path, str(exc).removeprefix(f"{path}: ")) from None
    return ds[()]


def _v5_names(path: Path) -> list[str]:
    import scipy.io

    try:
        return sorted(n for n, _, _ in scipy.io.whosmat(path))
    except Exception:
        return []
