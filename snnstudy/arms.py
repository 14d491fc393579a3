"""The three arms (event, depth, fusion): which inputs each sees, its network, its checkpoints."""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from snnstudy.data import Recording
from snnstudy.encoding import make_encoder
from snnstudy.errors import ConfigError
from snnstudy.model import SCNN, FusionSCNN
from snnstudy.model.neuron_models import neuron_params
from snnstudy.schema import ArmName

log = logging.getLogger(__name__)

#: The arms, as the config schema types ``arm.name``.
ARMS = tuple(str(a) for a in ArmName)
MODALITIES = {"event": ("event",), "depth": ("depth",), "fusion": ("event", "depth")}


def modalities(arm: str) -> tuple[str, ...]:
    if arm not in MODALITIES:
        raise ConfigError("arm.name", str(arm), f"choose one of {list(ARMS)}")
    return MODALITIES[str(arm)]


def encoders(encoding: Mapping, arm: str) -> list:
    """One encoder per input of the arm, in the order the network takes them, each the one its
    ``encoding.<modality>.name`` names."""
    return [make_encoder(encoding, m) for m in modalities(arm)]


class SpikeCache:
    """Deterministic encodings kept in memory, bit-packed where they are 0/1 (8x smaller than
    uint8), up to ``limit_mib`` for all the datasets that share it. Past the limit the rest are
    encoded every epoch, as without a cache: a paper-scale DVS-Gesture run (2 x 128 x 128 x 2000
    steps, 8 MB a sample packed) would otherwise hold its whole training set, 9 GB."""

    def __init__(self, limit_mib: float = 1024):
        self.limit = int(float(limit_mib) * 2**20)
        self.used = 0
        self.full = False
        self.store: dict = {}

    def get(self, key) -> np.ndarray | None:
        hit = self.store.get(key)
        if hit is None:
            return None
        shape, packed, bits = hit
        return np.unpackbits(packed, count=int(np.prod(shape))).reshape(shape) if bits else packed

    def put(self, key, x: np.ndarray) -> None:
        bits = x.max(initial=0) <= 1
        kept = np.packbits(x.reshape(-1)) if bits else x.copy()
        if self.used + kept.nbytes > self.limit:
            if not self.full:
                self.full = True
                log.warning("encoding.cache_spikes_mib=%g reached after %d samples: the rest are encoded "
                            "every epoch (raise it to keep more)", self.limit / 2**20, len(self.store))
            return
        self.store[key] = (x.shape, kept, bits)
        self.used += kept.nbytes


class ArmDataset(Dataset):
    """Recordings encoded into the arm's spike tensors: (*inputs, label).

    ``cache``: a :class:`SpikeCache` (shared by the run's datasets) that keeps a deterministic
    encoder's spikes after the first time they are asked for, instead of re-encoding them every
    epoch (UTD-MHAD depth: about 49 ms a sample). ``augment(x, rng)`` changes every sample as it
    is handed out (training only), after the cache, from a generator seeded with ``seed``.
    """

    def __init__(self, recordings: Sequence[Recording], encoders: Sequence, cache: SpikeCache | None = None,
                 augment=None, seed: int = 0):
        self.recordings = list(recordings)
        self.encoders = list(encoders)
        self.cache = cache
        self.cached = [cache is not None and bool(getattr(enc, "deterministic", False)) for enc in self.encoders]
        self.augment = augment
        self.rng = np.random.default_rng(seed)

    def __len__(self) -> int:
        return len(self.recordings)

    def spikes(self, i: int, k: int) -> np.ndarray:
        """Input ``k`` of recording ``i`` as uint8 (C, H, W, T), unaugmented."""
        key = (id(self), i, k)
        if self.cached[k]:
            hit = self.cache.get(key)
            if hit is not None:
                return hit
        # Spikes travel as uint8 (4x less host memory and transfer at paper scale, T=2000);
        # the network converts them to float once, on its device.
        x = np.minimum(self.encoders[k](self.recordings[i]), 255).astype(np.uint8)
        if self.cached[k]:
            self.cache.put(key, x)
        return x

    def __getitem__(self, i):
        xs = []
        for k in range(len(self.encoders)):
            x = self.spikes(i, k)
            if self.augment is not None:
                x = self.augment(x, self.rng)
            xs.append(torch.from_numpy(np.ascontiguousarray(x)))
        return (*xs, torch.tensor(self.recordings[i].label, dtype=torch.long))

    def input_shapes(self) -> list[tuple[int, ...]]:
        return [tuple(self.spikes(0, k).shape) for k in range(len(self.encoders))]


def _norm(neuron: Mapping) -> bool:
    if neuron["norm"] not in ("mean_only", "none"):
        raise ConfigError("neuron.norm", str(neuron["norm"]), "choose mean_only or none")
    return neuron["norm"] == "mean_only"


def build_model(cfg: Mapping, input_shapes: Sequence[tuple[int, ...]], n_classes: int) -> torch.nn.Module:
    """The arm's network, sized from its input shapes (C, H, W, T)."""
    arm, neuron, topo = str(cfg["arm"]["name"]), cfg["neuron"], cfg["topology"]
    params, dropout, norm = neuron_params(neuron), float(neuron["dropout"]), _norm(neuron)

    def scnn(shape):
        return SCNN(tuple(shape[:3]), n_classes, topo, params, dropout=dropout, norm=norm)

    if arm == "fusion":
        ev, dp = (scnn(s) for s in input_shapes)
        return FusionSCNN(ev, dp, n_classes, hidden=int(topo["dense"]), params=params, dropout=dropout,
                          norm=norm)
    (shape,) = input_shapes
    return scnn(shape)


def save_checkpoint(path: Path, model: torch.nn.Module, arm: str, input_shapes, classes) -> Path:
    torch.save(
        {
            "arm": str(arm),  # a plain str: weights_only loading refuses the schema's enum
            "input_shapes": [list(s) for s in input_shapes],
            "classes": list(classes),
            "state_dict": model.state_dict(),
        },
        path,
    )
    return path


def load_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated, not a torch file, ...
        raise ValueError(f"cannot read checkpoint {path}: {exc}") from exc
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt or "arm" not in ckpt:
        raise ValueError(f"{path} is not an snnstudy checkpoint (no 'arm'/'state_dict' entries)")
    return ckpt


def init_fusion(model: FusionSCNN, event_ckpt: dict, depth_ckpt: dict, classes: Sequence[str]) -> None:
    """Start the fusion extractors from trained single-modality arms."""
    for name, ckpt in (("event", event_ckpt), ("depth", depth_ckpt)):
        if ckpt["arm"] != name:
            raise ValueError(f"arm.init.{name}: the checkpoint is of the {ckpt['arm']!r} arm, not {name!r}")
        if list(ckpt["classes"]) != list(classes):
            raise ValueError(
                f"arm.init.{name}: trained on classes {ckpt['classes']}, but this run has {list(classes)}"
            )
    model.load_extractors(event_ckpt["state_dict"], depth_ckpt["state_dict"])

