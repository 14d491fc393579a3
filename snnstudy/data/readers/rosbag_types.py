"""What a bag holds for us: the message types we decode, and :class:`BagData`, what we return.

Kept apart from the reading so the writers (``data/writers.py``) and the integrity checks can
use the same definitions without importing the reader.
"""

from __future__ import annotations

from contextlib import contextmanager
from dataclasses import dataclass, field

import numpy as np

# Message definitions of the event-camera types (field layouts from the drivers' public .msg files).
MSG_DEFS = {
    "prophesee_event_msgs/msg/Event": "uint16 x\nuint16 y\ntime ts\nbool polarity\n",
    "prophesee_event_msgs/msg/EventArray": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nprophesee_event_msgs/Event[] events\n"
    ),
    "dvs_msgs/msg/Event": "uint16 x\nuint16 y\ntime ts\nbool polarity\n",
    "dvs_msgs/msg/EventArray": "std_msgs/Header header\nuint32 height\nuint32 width\ndvs_msgs/Event[] events\n",
    "prophesee_event_msgs/msg/PropheseeEvent": "uint16 x\nuint16 y\nbool p\nint64 t\n",
    "prophesee_event_msgs/msg/PropheseeEventBuffer": (
        "std_msgs/Header header\nprophesee_event_msgs/PropheseeEvent[] events\n"
    ),
    "event_camera_msgs/msg/EventPacket": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nuint64 seq\nuint64 time_base\n"
        "string encoding\nbool is_bigendian\nuint8[] events\n"
    ),
    "event_array_msgs/msg/EventArray": (
        "std_msgs/Header header\nuint32 height\nuint32 width\nuint64 seq\nuint64 time_base\n"
        "string encoding\nbool is_bigendian\nuint8[] events\n"
    ),
}
EVENT_TYPES = tuple(MSG_DEFS)
PACKET_TYPES = ("event_camera_msgs/msg/EventPacket", "event_array_msgs/msg/EventArray")
IMAGE_TYPE = "sensor_msgs/msg/Image"


def typestore_with_event_msgs(ros2: bool):
    """A rosbags typestore that knows the standard messages plus the event-camera ones."""
    from rosbags.typesys import Stores, get_types_from_msg, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    types = {}
    for name, text in MSG_DEFS.items():
        types.update(get_types_from_msg(text, name))
    ts.register(types)
    return ts


@contextmanager
def _idl_with_includes():
    """ROS 2 recorders store a connection's types as IDL (``ros2idl``): one IDL per type, each
    with ``#include`` lines naming the others, which rosbags' IDL parser does not take. While a
    bag opens, its IDL is read without those lines (the included types are the schema's other
    IDLs, or else the standard and event-camera types we know)."""
    import rosbags.highlevel.anyreader as anyreader

    parse = anyreader.get_types_from_idl
    known = typestore_with_event_msgs(True).fielddefs

    def without_includes(text: str):
        kept = "\n".join(line for line in text.splitlines() if not line.lstrip().startswith("#"))
        return {**known, **parse(kept)}

    anyreader.get_types_from_idl = without_includes
    try:
        yield
    finally:
        anyreader.get_types_from_idl = parse


@dataclass
class BagData:
    """Both streams of one bag on one clock (us since ``t0_ns``, the earliest stamp)."""

    path: str
    format: str
    topics: dict[str, str]
    t0_ns: int = 0
    event_topic: str | None = None
    events: np.ndarray | None = None
    triggers: np.ndarray | None = None
    width: int = 0
    height: int = 0
    depth_topic: str | None = None
    depth: np.ndarray | None = None
    depth_t_us: np.ndarray | None = None
    notes: list[str] = field(default_factory=list)

    @property
    def duration_us(self) -> int:
        ends = []
        if self.events is not None and len(self.events):
            ends.append(int(self.events["t"][-1]))
        if self.depth_t_us is not None and len(self.depth_t_us):
            ends.append(int(self.depth_t_us[-1]))
        return max(ends) + 1 if ends else 0
