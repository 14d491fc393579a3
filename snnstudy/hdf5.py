"""Bounds for HDF5 files from outside (MAT v7.3 recordings, NIR graphs, netx networks): a
dataset is read only when its declared size is plausible for the bytes the file really stores,
so a 2 KB file declaring gigabytes is refused, naming itself, before anything is allocated."""

from __future__ import annotations

from pathlib import Path

import numpy as np

#: How much smaller a dataset's stored bytes may be than its declared size (compressed depth or
#: weights shrink, but not a thousandfold); HDF5 keeps tiny datasets in the header, so a few KB
#: are always allowed.
MAX_COMPRESSION = 1000
SMALL = 64 * 1024


def declared_bytes(ds) -> int:
    return int(np.prod(ds.shape, dtype=np.float64)) * ds.dtype.itemsize if ds.shape else ds.dtype.itemsize


def check_dataset(path: str | Path, ds, cap_bytes: int) -> int:
    """``ds``'s declared size, or a ValueError naming ``path`` when it exceeds ``cap_bytes`` or the
    stored bytes allow."""
    declared = declared_bytes(ds)
    if declared > cap_bytes:
        raise ValueError(f"{path}: {ds.name} declares {declared / 2**20:.1f} MiB {ds.shape}, more than the "
                         f"{cap_bytes / 2**20:.0f} MiB allowed")
    stored = int(ds.id.get_storage_size())
    if declared > SMALL and declared > stored * MAX_COMPRESSION:
        raise ValueError(f"{path}: {ds.name} declares {declared / 2**20:.1f} MiB {ds.shape} but stores {stored} "
                         "bytes (truncated, or never written)")
    return declared


def check_file(path: str | Path, cap_bytes: int) -> None:
    """Every dataset of an HDF5 file bounded, and all of them together within ``cap_bytes``."""
    import h5py

    total = 0

    def visit(name, obj):
        nonlocal total
        if isinstance(obj, h5py.Dataset):
            total += check_dataset(path, obj, cap_bytes)
            if total > cap_bytes:
                raise ValueError(f"{path}: its datasets declare more than the {cap_bytes / 2**20:.0f} MiB allowed")

    with h5py.File(path, "r") as f:
        f.visititems(visit)
