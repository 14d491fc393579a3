"""Bounds for HDF5 files from outside (MAT v7.3 recordings, NIR graphs, netx networks): a
dataset is read only when its declared size is plausible for the bytes the file really stores,
so a 2 KB file declaring gigabytes is refused, naming itself, before anything is allocated.

Only what the file itself holds is read: a dataset kept in other files (HDF5 external storage,
a virtual dataset) and a soft or external link are refused, since they make HDF5 open or read
any path the file names (another recording, /dev/zero, a FIFO that blocks forever)."""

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


def member(path: str | Path, group, name: str):
    """``group[name]``, or None when there is none; a soft or external link there is refused
    (a ValueError naming ``path``) before HDF5 follows it."""
    import h5py

    link = group.get(name, getlink=True)
    if link is None:
        return None
    if not isinstance(link, h5py.HardLink):
        raise ValueError(f"{path}: {_link_line(name, link)}")
    return group[name]


def _link_line(name: str, link) -> str:
    import h5py

    if isinstance(link, h5py.ExternalLink):
        return f"{name} is a link into another file ({link.filename!r}), which is not followed"
    return f"{name} is a soft link (to {link.path!r}), which is not followed"


def check_dataset(path: str | Path, ds, cap_bytes: int) -> int:
    """``ds``'s declared size (with what its strings claim), or a ValueError naming ``path`` when it
    is no dataset, keeps its data outside the file, holds no plain values, or exceeds
    ``cap_bytes`` or what the stored bytes allow."""
    import h5py

    if not isinstance(ds, h5py.Dataset):
        raise ValueError(f"{path}: {ds.name} is an HDF5 {type(ds).__name__.lower()}, not a dataset")
    if ds.is_virtual:
        raise ValueError(f"{path}: {ds.name} is a virtual dataset (its data lie in other files, which are not read)")
    if ds.external:
        raise ValueError(f"{path}: {ds.name} keeps its data in another file ({ds.external[0][0]!r}), which is not "
                         "read")
    _check_dtype(path, ds)
    values = declared_bytes(ds)
    declared = values + _string_bytes(path, ds)
    if declared > cap_bytes:
        raise ValueError(f"{path}: {ds.name} declares {declared / 2**20:.1f} MiB {ds.shape}, more than the "
                         f"{cap_bytes / 2**20:.0f} MiB allowed")
    stored = int(ds.id.get_storage_size())
    if values > SMALL and values > stored * MAX_COMPRESSION:
        raise ValueError(f"{path}: {ds.name} declares {values / 2**20:.1f} MiB {ds.shape} but stores {stored} "
                         "bytes (truncated, or never written)")
    return declared


def _check_dtype(path, ds) -> None:
    """Plain values only, read as they are stored: numbers, fixed-length bytes, compounds and arrays
    of them, and (at the top level) variable-length strings, which _string_bytes bounds. A
    reference, an opaque blob or other variable-length data is no value these readers take, and
    HDF5 allocates what each element's descriptor claims before it reads a byte."""
    import h5py

    dt = ds.dtype
    if h5py.check_string_dtype(dt) and dt.kind == "O":
        return
    todo = [dt]
    while todo:
        d = todo.pop()
        if d.subdtype is not None:
            todo.append(d.subdtype[0])
        elif d.fields:
            todo.extend(f[0] for f in d.fields.values())
        elif h5py.check_ref_dtype(d) is not None:
            raise ValueError(f"{path}: {ds.name} holds HDF5 object references, which are not followed")
        elif d.kind == "O":
            raise ValueError(f"{path}: {ds.name} holds variable-length data ({dt}), which no file read here has")
        elif d.kind not in "biufcS":
            raise ValueError(f"{path}: {ds.name} holds {d} data (opaque, or of no numeric type), which no file "
                             "read here has")


def _string_bytes(path, ds) -> int:
    """How many bytes a variable-length string dataset's elements claim, from their stored
    descriptors (a 4-byte length and a heap id each): many elements may name one large stored
    string, and HDF5 allocates each claimed length before it checks it against the heap (a 2 KB
    file made it allocate 2 GiB), so the lengths are read from the file's bytes and summed first.
    Only the layout h5py writes (contiguous, all of it stored) is read."""
    import h5py

    if not (h5py.check_string_dtype(ds.dtype) and ds.dtype.kind == "O") or ds.shape is None:
        return 0  # no strings, or an empty dataspace (read as h5py.Empty)
    count = int(np.prod(ds.shape, dtype=np.int64))
    offset, stored = ds.id.get_offset(), int(ds.id.get_storage_size())
    sizeof_addr = ds.file.id.get_create_plist().get_sizes()[0]
    record = 4 + sizeof_addr + 4
    if ds.id.get_create_plist().get_layout() != h5py.h5d.CONTIGUOUS or offset is None or stored != count * record:
        raise ValueError(f"{path}: {ds.name} holds variable-length strings not stored as one contiguous block, "
                         "which is not read")
    with open(path, "rb") as f:  # the same file HDF5 opened, at the block's address in it
        size = f.seek(0, 2)
        f.seek(offset)
        raw = f.read(stored)
    if len(raw) != stored:
        raise ValueError(f"{path}: {ds.name}'s strings lie past the end of the file (truncated)")
    claimed = int(np.frombuffer(raw, np.dtype([("n", "<u4"), ("heap", f"V{record - 4}")]))["n"].sum(dtype=np.int64))
    if claimed > size:  # each string is stored once, uncompressed, in the file's heap
        raise ValueError(f"{path}: {ds.name}'s {count} strings claim {claimed / 2**20:.1f} MiB, more than the "
                         f"file's {size} bytes (many of them naming one stored string?)")
    return claimed


def check_file(path: str | Path, cap_bytes: int) -> None:
    """Every link of an HDF5 file a hard one, every dataset bounded, and all of them together
    within ``cap_bytes``."""
    import h5py

    total = 0

    def visit(name, obj):
        nonlocal total
        if isinstance(obj, h5py.Dataset):
            total += check_dataset(path, obj, cap_bytes)
            if total > cap_bytes:
                raise ValueError(f"{path}: its datasets declare more than the {cap_bytes / 2**20:.0f} MiB allowed")

    with h5py.File(path, "r") as f:
        # the first link that is no hard one (an exception raised inside this visit would not pass)
        bad = f.visititems_links(lambda name, link: None if isinstance(link, h5py.HardLink) else (name, link))
        if bad:
            raise ValueError(f"{path}: {_link_line(*bad)}")
        f.visititems(visit)
