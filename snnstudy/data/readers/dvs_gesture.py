"""The IBM DVS128 Gesture release: ``userNN_<light>.aedat`` + ``userNN_<light>_labels.csv``.

Each label row is sliced on its own (``start <= t < end``): rows of one class can repeat in a
trial and intervals can overlap, so rows are never merged or deduplicated.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .errors import DataFormatError

CLASSES = (
    "hand_clapping",
    "right_hand_wave",
    "left_hand_wave",
    "right_arm_clockwise",
    "right_arm_counter_clockwise",
    "left_arm_clockwise",
    "left_arm_counter_clockwise",
    "arm_roll",
    "air_drums",
    "air_guitar",
    "other_gestures",
)
SENSOR_SIZE = (128, 128)
# the release's AEDAT 3.1 files; the same layout recorded with DV as AEDAT 4 is read too
TRIAL = re.compile(r"^user(\d+)_([a-z_]+?)\.aedat4?$", re.IGNORECASE)
LABEL_HEADER = ("class", "startTime_usec", "endTime_usec")
TRAIN_USERS = range(1, 24)  # official split: users 01-23 train, 24-29 test


@dataclass(frozen=True)
class Trial:
    path: Path
    labels: Path
    user: int
    light: str


def read_labels(path: str | Path, n_classes: int | None = len(CLASSES)) -> np.ndarray:
    """Rows ``(class, start_us, end_us)`` of a labels CSV as an int64 (N, 3) array, in file order."""
    path = Path(path)
    try:
        text = path.read_text(encoding="utf-8-sig")
    except (OSError, UnicodeDecodeError) as exc:
        raise DataFormatError(path, f"cannot read labels: {exc}") from exc
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    if not lines or tuple(c.strip() for c in lines[0].split(",")) != LABEL_HEADER:
        raise DataFormatError(path, f"labels header must be {','.join(LABEL_HEADER)!r}, got {lines[:1]}")
    rows = []
    for i, ln in enumerate(lines[1:], start=2):
        parts = ln.split(",")
        try:
            c, s, e = (int(float(p)) for p in parts)
        except (ValueError, OverflowError):  # not a number, nan, inf
            raise DataFormatError(path, f"line {i}: expected 3 integers, got {ln!r}") from None
        if max(abs(c), abs(s), abs(e)) >= 2**63:
            raise DataFormatError(path, f"line {i}: {ln!r} holds a value beyond 64-bit integers")
        if n_classes is not None and not 1 <= c <= n_classes:
            raise DataFormatError(path, f"line {i}: class {c} outside 1..{n_classes}")
        if e <= s:
            raise DataFormatError(path, f"line {i}: end {e} <= start {s}")
        rows.append((c, s, e))
    return np.array(rows, np.int64).reshape(-1, 3)


def slice_rows(
    events: np.ndarray,
    rows: np.ndarray,
    path: str | Path,
    t_range: tuple[int, int] | None = None,
    row_numbers: list[int] | None = None,
) -> list[tuple[int, np.ndarray, int, int]]:
    """``(class, events in [start, end) rebased to start, start, end)`` for each row.

    A row that does not overlap the recording (``t_range``, default the events' span) is an
    error: it means the labels belong to another file or the recording is cut short.
    ``row_numbers`` are the rows' 1-based positions in the CSV, for the message.
    """
    t = events["t"]
    lo, hi = t_range if t_range is not None else ((int(t[0]), int(t[-1])) if len(t) else (0, -1))
    sorted_t = len(t) < 2 or bool(np.all(t[1:] >= t[:-1]))
    out = []
    for k, (c, s, e) in enumerate(rows):
        if e <= lo or s > hi:
            num = row_numbers[k] if row_numbers is not None else k + 1
            raise DataFormatError(
                path, f"label row {num} ({c},{s},{e}) lies outside the recording [{lo}, {hi}] us"
            )
        if sorted_t:
            i, j = np.searchsorted(t, [s, e], side="left")
            seg = events[i:j].copy()
        else:
            seg = events[(t >= s) & (t < e)].copy()
        seg["t"] -= s
        out.append((int(c), seg, int(s), int(e)))
    return out


def find_trials(root: str | Path) -> list[Trial]:
    """All trials under ``root`` (the release folder or its parent), sorted by user and light."""
    root = Path(root)
    if not root.is_dir():
        raise DataFormatError(root, "DVS-Gesture root is not a directory")
    found = []
    for p in sorted([*root.rglob("*.aedat"), *root.rglob("*.aedat4")]):
        m = TRIAL.match(p.name)
        if not m:
            continue
        found.append(Trial(p, p.with_name(p.stem + "_labels.csv"), int(m[1]), m[2].lower()))
    return sorted(found, key=lambda tr: (tr.user, tr.light))


def official_split(root: str | Path, trials: list[Trial]) -> dict[str, list[Trial]]:
    """Train/test trials from ``trials_to_train.txt`` / ``trials_to_test.txt`` when the release
    has them, else by user (01-23 train, 24-29 test)."""
    root = Path(root)
    lists = {}
    for name in ("train", "test"):
        hits = list(root.rglob(f"trials_to_{name}.txt"))
        if hits:
            lists[name] = {Path(ln.strip()).name for ln in hits[0].read_text().splitlines() if ln.strip()}
    if len(lists) == 2:
        return {k: [tr for tr in trials if tr.path.name in v] for k, v in lists.items()}
    return {
        "train": [tr for tr in trials if tr.user in TRAIN_USERS],
        "test": [tr for tr in trials if tr.user not in TRAIN_USERS],
    }
