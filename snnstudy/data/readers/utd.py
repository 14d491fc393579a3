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

        name = _v5_variable(path, names)
        try:
            mat = scipy.io.loadmat(path, variable_names=[name])
        except Exception as exc:
            raise DataFormatError(path, f"corrupt MAT v5 file: {exc}") from exc
        arr = np.asarray(mat[name])
        _check_numeric(path, name, arr.dtype)
        if arr.ndim == 2:
            arr = arr[:, :, None]
        if arr.ndim != 3:
            raise DataFormatError(path, f"{name} has shape {arr.shape}, expected (H, W, F)")
        vol = np.moveaxis(arr, 2, 0)
    else:
        import h5py

        try:
            with h5py.File(path, "r") as f:
                found = [n for n in names if n in f]
                if not found:
                    raise DataFormatError(path, f"no variable {' or '.join(names)} (file has {sorted(f)})")
                arr = _bounded_read(path, f, found[0])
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
#: Item sizes of the MATLAB classes of a numeric array, by the names scipy's whosmat gives them.
V5_ITEMSIZE = {"double": 8, "single": 4, "int8": 1, "uint8": 1, "int16": 2, "uint16": 2, "int32": 4, "uint32": 4,
               "int64": 8, "uint64": 8, "logical": 1}


def _v5_variable(path: Path, names) -> str:
    """The first of ``names`` a MAT v5 file holds, checked from the variable headers alone: a numeric
    array declaring at most MAX_SAMPLE_BYTES. (zlib inflates a thousandfold, and a cell or struct
    may hold many elements of up to 4 GiB each, so loadmat would allocate before any later check.)"""
    import scipy.io

    try:
        heads: dict = {}
        listed = scipy.io.whosmat(path)
        for (n, shape, kind), cplx in zip(listed, _v5_complex(path, len(listed)), strict=True):
            heads.setdefault(n, (shape, kind, cplx))  # loadmat reads the first of a repeated name
    except Exception as exc:
        raise DataFormatError(path, f"corrupt MAT v5 file: {exc}") from exc
    found = [n for n in names if n in heads]
    if not found:
        raise DataFormatError(path, f"no variable {' or '.join(names)} (file has {sorted(heads)})")
    shape, kind, cplx = heads[found[0]]
    if kind not in V5_ITEMSIZE:
        raise DataFormatError(path, f"{found[0]} is a MATLAB {kind} array, not a numeric depth array")
    if cplx:  # twice the size it declares, and depth is real
        raise DataFormatError(path, f"{found[0]} is a complex MATLAB {kind} array, not a real depth array")
    declared = int(np.prod(shape, dtype=np.float64)) * V5_ITEMSIZE[kind]
    if declared > MAX_SAMPLE_BYTES:
        raise DataFormatError(path, f"{found[0]} declares {declared / 2**20:.1f} MiB {shape}, more than the "
                                    f"{MAX_SAMPLE_BYTES / 2**20:.0f} MiB allowed")
    return found[0]


def _v5_complex(path: Path, count: int) -> list[bool]:
    """Whether each of a MAT v5 file's first ``count`` variables is complex, from its array flags
    (whosmat does not say): each variable is a data element (type, byte count), its matrix
    possibly zlib-compressed, whose first sub-element holds the flags (0x0800: complex)."""
    import struct
    import zlib

    out = []
    with open(path, "rb") as f:
        f.seek(126)
        order = "<" if f.read(2) == b"IM" else ">"
        pos = 128
        while len(out) < count:
            f.seek(pos)
            kind, nbytes = struct.unpack(order + "II", f.read(8))
            head = f.read(min(nbytes, 4096))
            if kind == 15:  # miCOMPRESSED: a miMATRIX element inside
                head = zlib.decompressobj().decompress(head, 24)[8:]
            out.append(bool(struct.unpack_from(order + "I", head, 8)[0] & 0x0800))  # after the flags' own tag
            pos += 8 + nbytes
    return out


def _bounded_read(path: Path, f, name: str) -> np.ndarray:
    """An HDF5 dataset read only when it is numeric, kept in the file itself, and its declared size
    is plausible for the bytes it really holds."""
    from snnstudy.hdf5 import check_dataset, member

    try:
        ds = member(path, f, name)
        check_dataset(path, ds, MAX_SAMPLE_BYTES)
    except ValueError as exc:
        raise DataFormatError(path, str(exc).removeprefix(f"{path}: ")) from None
    _check_numeric(path, name, ds.dtype)
    return ds[()]


def _check_numeric(path: Path, name: str, dtype: np.dtype) -> None:
    """Depth is a numeric array: a MATLAB cell, struct, string or complex array under the depth
    variable's name is refused, naming the file (it would not convert to uint16)."""
    if dtype.kind not in "biuf":
        raise DataFormatError(path, f"{name} holds {dtype} data (a MATLAB cell, struct, string or complex array?), "
                                    "not a numeric depth array")
