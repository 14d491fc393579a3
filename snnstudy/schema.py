"""The config's types and allowed values: checked when Hydra composes, and by ``validate``.

Each group option in conf/ starts its defaults list with its schema (``/TrainSchema@_here_``), so a
wrong type (``train.epochs=three``), an unknown key or a value outside a fixed set of choices
(``encoding.depth.transform=cubic``) fails while composing, ``--cfg job`` included. Values
types cannot bound (``train.epochs=0``, an input pool larger than the input) are checked by
``validate``, which the command line and ``job.run`` call before any data is loaded or any
record made. The yaml files hold the values; the schemas only say what a value may be, so every
field is mandatory here (``MISSING``) and a yaml that leaves one out fails composition.

Deliberately open (no schema): ``data`` (each source declares its own), ``sweep``,
``experiment`` and ``pipeline``.

Light on purpose: no torch import at module level (``snnstudy`` registers these on import, and
``--cfg job`` must stay fast). The checks that need a plugin's registry import it last.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from enum import StrEnum
from typing import Any

from omegaconf import MISSING

from snnstudy.errors import ConfigError

#: A number as written: ``10`` stays an int and ``0.5`` a float (a float type would turn the
#: yaml's ``dt_ms: 10`` into 10.0, and records, fingerprints and sweep points would differ).
Number = int | float

# --- fixed choices (StrEnum: the values compare and print as plain strings) -------------------


class ArmName(StrEnum):
    event = "event"
    depth = "depth"
    fusion = "fusion"


class InitSource(StrEnum):
    arms = "arms"  # the fusion extractors start from trained event/depth runs
    scratch = "scratch"


class Accumulate(StrEnum):
    binary = "binary"  # at most one spike per cell and bin
    count = "count"  # events per cell and bin


class Transform(StrEnum):
    linear = "linear"  # t_s = (1 - d/d_max) T_s, the paper
    log = "log"  # log1p(d) / log1p(d_max) in place of d/d_max


class Ordering(StrEnum):
    paper = "paper"  # far pixels spike first, as the paper's formula gives
    near_first = "near_first"


class DMax(StrEnum):
    frame = "frame"  # the largest depth of each frame
    fixed = "fixed"  # encoding.depth.d_max_mm


class Polarity(StrEnum):
    none = "none"  # one channel
    frame_difference = "frame_difference"  # [OFF, ON] from depth changes between frames


class Timing(StrEnum):
    start = "start"  # frames at their own times from the recording's start; the window cuts the rest
    fit = "fit"  # every recording's frames spread evenly over the window (time-normalised)
    resample = "resample"  # every recording resampled to the window's length at its own frame rate


class Norm(StrEnum):
    mean_only = "mean_only"
    none = "none"


class NeuronMode(StrEnum):
    float = "float"  # float states, raw weights
    exact = "exact"  # lava-dl's fixed-point numerics bit for bit


# --- group schemas ---------------------------------------------------------------------------


@dataclass
class LossSchema:
    true_rate: Number = MISSING
    false_rate: Number = MISSING


@dataclass
class TrainSchema:
    optimizer: str = MISSING  # a name in snnstudy.train.OPTIMIZERS
    lr: Number = MISSING
    weight_decay: Number = MISSING
    schedule: str = MISSING  # a name in snnstudy.train.SCHEDULES
    grad_clip: Number | None = MISSING
    epochs: int = MISSING
    batch_size: int = MISSING
    seed: int = MISSING
    device: str = MISSING
    num_threads: int | None = MISSING
    loss: LossSchema = field(default_factory=LossSchema)
    latency_samples: int = MISSING
    test_every: int | None = 1  # score the test split every N epochs and at the last; null: at the last only


@dataclass
class AugmentSchema:
    """Training-only random changes of the encoded spikes (0 = off): each a largest fraction."""

    shift: Number = MISSING  # of the width / height, either way
    scale: Number = MISSING  # zoom in or out by up to this
    stretch: Number = MISSING  # of the duration, slower or faster
    offset: Number = MISSING  # of the window, earlier or later
    drop: Number = MISSING  # probability that a spike is removed (depth holes, dropped returns)


@dataclass
class EncodingSchema:
    """The time base both modalities share; ``event`` and ``depth`` come from the
    ``encoding/event`` and ``encoding/depth`` subgroups, each typed by its own encoder's schema."""

    dt_ms: Number = MISSING
    sample_ms: Number = MISSING
    event: Any = MISSING
    depth: Any = MISSING
    cache_spikes: bool = MISSING  # keep deterministic encodings (bit-packed) instead of re-encoding every epoch
    cache_spikes_mib: Number = 1024  # at most this much memory for them, all of a run's splits together
    augment: AugmentSchema = field(default_factory=AugmentSchema)


@dataclass
class ConvSchema:
    channels: int = MISSING
    kernel: int = MISSING
    padding: int | None = None  # null = kernel // 2 (same size)


@dataclass
class TopologySchema:
    input_pool: int = MISSING
    conv1: ConvSchema = field(default_factory=ConvSchema)
    pool1: int = MISSING
    conv2: ConvSchema = field(default_factory=ConvSchema)
    pool2: int = MISSING
    dense: int = MISSING
    weight_scale: Number = MISSING


@dataclass
class ArmSchema:
    name: ArmName = MISSING


@dataclass
class FusionInitSchema:
    source: InitSource = MISSING
    event: str | None = MISSING  # a checkpoint path, an MLflow run id, or latest
    depth: str | None = MISSING
    experiment: str | None = MISSING


@dataclass
class FusionArmSchema(ArmSchema):
    init: FusionInitSchema = field(default_factory=FusionInitSchema)
    freeze_extractors: bool = MISSING


@dataclass
class TrackingSchema:
    uri: str = MISSING
    artifact_root: str = MISSING
    experiment: str = MISSING
    run_name: str | None = MISSING
    log_model: bool = MISSING
    best_of: str | None = None  # set by +best_of=NAME: the study whose recommended config this run trains


@dataclass
class DebugSchema:
    epochs: int = MISSING


#: Keys renamed when encoding split into its event and depth parts (0.1 -> 0.2): old -> new.
RENAMED = {
    "encoding.event_size": "encoding.event.size",
    "encoding.event_accumulate": "encoding.event.accumulate",
    "encoding.depth_size": "encoding.depth.size",
    **{f"encoding.{k}": f"encoding.depth.{k}"
       for k in ("transform", "ordering", "d_max", "d_max_mm", "polarity", "min_change_mm", "window_ms")},
}

#: The schemas, stored in Hydra's ConfigStore under their class names (at the root, so
#: ``--help`` lists them with no group). A yaml option names its own in its defaults list,
#: e.g. ``- /TrainSchema@_here_``.
SCHEMAS = (TrainSchema, EncodingSchema, TopologySchema, ArmSchema,
           FusionArmSchema, TrackingSchema, DebugSchema)


def register() -> None:
    """Put the schemas in Hydra's ConfigStore (idempotent; ``import snnstudy`` calls it)."""
    from hydra.core.config_store import ConfigStore

    cs = ConfigStore.instance()
    for node in SCHEMAS:
        cs.store(name=node.__name__, node=node)


# --- range checks ----------------------------------------------------------------------------


def check_range(cfg: Mapping, key: str, prefix: str, low: float | None = None, high: float | None = None,
            low_open: bool = False, high_open: bool = False, optional: bool = False) -> None:
    """``prefix.key`` is a finite number within the bounds (or null when ``optional``)."""
    value = cfg.get(key)
    if value is None and optional:
        return
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    ok = ok and (low is None or (value > low if low_open else value >= low))
    ok = ok and (high is None or (value < high if high_open else value <= high))
    if ok:
        return
    if low is not None and high is not None:
        bounds = f"in {'(' if low_open else '['}{low:g}, {high:g}{')' if high_open else ']'}"
    elif low is not None:
        bounds = f"{'>' if low_open else '>='} {low:g}"
    else:
        bounds = f"{'<' if high_open else '<='} {high:g}"
    what = "" if isinstance(value, int) and not isinstance(value, bool) else "a finite number "
    raise ConfigError(f"{prefix}.{key}", value, f"must be {what}{bounds}" + (" or null" if optional else ""))


def _train(train: Mapping) -> None:
    check_range(train, "epochs", "train", 1)
    check_range(train, "batch_size", "train", 1)
    check_range(train, "lr", "train", 0, low_open=True)
    check_range(train, "weight_decay", "train", 0)
    check_range(train, "grad_clip", "train", 0, low_open=True, optional=True)
    check_range(train, "seed", "train", 0, 2**32 - 1)
    check_range(train, "num_threads", "train", 1, optional=True)
    check_range(train, "latency_samples", "train", 1)
    check_range(train, "test_every", "train", 1, optional=True)
    for key in ("true_rate", "false_rate"):
        check_range(train["loss"], key, "train.loss", 0, 1)
    device = str(train["device"])
    kind, _, index = device.partition(":")
    if kind not in ("auto", "cpu", "cuda", "mps") or (index and (kind != "cuda" or not index.isdigit())):
        raise ConfigError("train.device", device, "choose auto (CUDA when present), cpu, cuda, cuda:N or mps")


def _device(device: str) -> None:
    """CUDA asked for by name must be there (imports torch, so it runs last)."""
    if not device.startswith("cuda"):
        return
    import torch

    if not torch.cuda.is_available():
        raise ConfigError("train.device", device, "CUDA is not available here; use auto or cpu")
    index = int(device.partition(":")[2] or 0)
    if index >= torch.cuda.device_count():
        raise ConfigError("train.device", device, f"this machine has {torch.cuda.device_count()} CUDA device(s)")


def _encoding(encoding: Mapping) -> None:
    check_range(encoding, "dt_ms", "encoding", 0, low_open=True)
    dt = float(encoding["dt_ms"])
    value = encoding.get("sample_ms")
    if not (isinstance(value, int | float) and math.isfinite(value) and value >= dt):
        raise ConfigError("encoding.sample_ms", value, f"must be a finite number >= encoding.dt_ms ({dt:g})")
    if "cache_spikes_mib" in encoding:
        check_range(encoding, "cache_spikes_mib", "encoding", 0)
    augment = encoding.get("augment") or {}
    for key in ("shift", "scale", "stretch", "offset"):
        check_range(augment, key, "encoding.augment", 0, 0.5)
    check_range(augment, "drop", "encoding.augment", 0, 1, high_open=True)


def _topology(topology: Mapping) -> None:
    for key in ("input_pool", "pool1", "pool2", "dense"):
        check_range(topology, key, "topology", 1)
    for conv in ("conv1", "conv2"):
        for key in ("channels", "kernel"):
            check_range(topology[conv], key, f"topology.{conv}", 1)
        # wider than kernel - 1 adds border outputs that see only zeros (and no model file could load it)
        check_range(topology[conv], "padding", f"topology.{conv}", 0, topology[conv]["kernel"] - 1, optional=True)
    check_range(topology, "weight_scale", "topology", 0, low_open=True)


def _no_unknown_keys(node, prefix: str) -> None:
    """A typed node holds only its schema's keys (``+train.epochz=3`` adds one past the types)."""
    from omegaconf import DictConfig, OmegaConf

    if not isinstance(node, DictConfig):
        return
    schema = OmegaConf.get_type(node)
    if dataclasses.is_dataclass(schema):
        names = [f.name for f in dataclasses.fields(schema)]
        for key in node:
            if key not in names:
                value = OmegaConf.to_container(node, resolve=False)[key]
                raise ConfigError(f"{prefix}.{key}", value, f"no such key; the keys here are {names}")
    for key in node:
        _no_unknown_keys(node._get_node(key), f"{prefix}.{key}")
