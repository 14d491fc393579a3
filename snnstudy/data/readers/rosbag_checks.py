"""Integrity of a bag's messages: header stamps against bag (index) times, events against the
stamps of the messages around them and against the sensor the messages declare, so that
overwritten bytes inside a message fail instead of decoding to events minutes away.
"""

from __future__ import annotations

import numpy as np

from .errors import DataFormatError
from .rosbag_types import BagData

# Clocks of a bag may disagree by transport delay and jitter, never by seconds: a message whose
# header stamp is this far from its bag time (after the usual offset), or whose events are this
# far outside its neighbours' stamps, is corrupt.
MESSAGE_TIME_TOLERANCE_US = 1_000_000


def _corrupt(path, topic, k, recv, why):
    return DataFormatError(path, f"corrupt data in message {k} of {topic} (bag time {recv} ns): {why}")


def _check_stamps(path, topic, stamp_ns, recv_ns, tol_us):
    """Header stamps must follow the bag's own (index) times, up to one offset for the whole
    topic (transport delay, or a bag re-recorded later) and the tolerance."""
    if not len(stamp_ns) or tol_us is None:
        return
    d = np.asarray(stamp_ns, np.int64) - np.asarray(recv_ns, np.int64)
    off = int(np.median(d))
    bad = np.flatnonzero(np.abs(d - off) > tol_us * 1000)
    if len(bad):
        k = int(bad[0])
        raise _corrupt(path, topic, k, int(recv_ns[k]),
                       f"its header stamp {int(stamp_ns[k])} ns is {(d[k] - off) / 1e9:+.3f} s away from its bag "
                       f"time (other messages: {off / 1e9:+.3f} s)")


def _check_messages(path, out: BagData, ev, ev_ns, msg_of, stamp_ns, recv_ns, tol_us):
    """Each event message: stamp consistent with the index, events on the declared sensor and
    between its neighbours' stamps (within the tolerance)."""
    topic = out.event_topic
    _check_stamps(path, topic, stamp_ns, recv_ns, tol_us)
    if not len(ev):
        return
    if out.width and out.height:
        off_sensor = np.flatnonzero((ev["x"] >= out.width) | (ev["y"] >= out.height))
        if len(off_sensor):
            i = int(off_sensor[0])
            k = int(msg_of[i])
            raise _corrupt(path, topic, k, int(recv_ns[k]), f"event at x={int(ev['x'][i])}, y={int(ev['y'][i])} "
                                                            f"is outside the {out.width}x{out.height} sensor")
    if tol_us is None:
        return
    ref = np.asarray(stamp_ns, np.int64)
    gap0 = ref[1] - ref[0] if len(ref) > 1 else 0
    lo = np.concatenate(([ref[0] - abs(gap0)], ref[:-1]))
    hi = np.concatenate((ref[1:], [ref[-1] + abs(ref[-1] - ref[-2]) if len(ref) > 1 else ref[-1]]))
    # events are on the stamps' clock up to one offset (stamped at the packet's end, or start)
    ends = np.flatnonzero(np.diff(np.r_[msg_of, -1]))
    shift = int(np.median(ev_ns[ends] - ref[msg_of[ends]]))
    t = ev_ns - shift
    tol = tol_us * 1000
    outside = np.flatnonzero((t < lo[msg_of] - tol) | (t > hi[msg_of] + tol))
    if len(outside):
        i = int(outside[0])
        k = int(msg_of[i])
        raise _corrupt(path, topic, k, int(recv_ns[k]),
                       f"event time {int(ev_ns[i])} ns lies {_away(t[i], lo[k], hi[k])} the stamps of the messages "
                       f"around it")


def _away(t, lo, hi) -> str:
    return f"{(lo - t) / 1e9:.3f} s before" if t < lo else f"{(t - hi) / 1e9:.3f} s after"
