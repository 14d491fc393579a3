"""The three arms (event, depth, fusion): which inputs each sees, its network, its checkpoints."""

from __future__ import annotations

import hashlib
import logging
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from torch.utils.data import Dataset

from snnstudy.data import Recording
from snnstudy.encoding import make_encoder
from snnstudy.errors import ConfigError, first_line
from snnstudy.model import SCNN, FusionSCNN
from snnstudy.model.neuron_models import neuron_params
from snnstudy.records import INIT_TAG_PREFIX
from snnstudy.schema import ArmName

log = logging.getLogger(__name__)

#: The arms, as the config schema types ``arm.name``.
ARMS = tuple(str(a) for a in ArmName)


class Arm:
    """One arm: the inputs it sees (in the order its network takes them), its network, and how
    that network starts. The event and depth arms are one modality each; see ``FusionArm``."""

    #: arms whose trained runs this one starts from (a pipeline runs them first)
    needs: tuple[str, ...] = ()

    def __init__(self, name: str, modalities: tuple[str, ...]):
        self.name, self.modalities = name, modalities

    def build(self, cfg: Mapping, input_shapes: Sequence[tuple[int, ...]], n_classes: int) -> torch.nn.Module:
        (shape,) = input_shapes
        return _scnn(cfg, shape, n_classes)

    def initialise(self, model: torch.nn.Module, cfg: Mapping, classes: Sequence[str], resolve) -> dict[str, str]:
        """Start ``model`` where the config says (``resolve(spec, arm, tracking)`` finds a
        checkpoint); the tags that say where it started. A single-modality arm starts fresh."""
        return {}

    def pipeline_overrides(self, done: Mapping[str, str]) -> list[str]:
        """A pipeline step's overrides, given the run ids of the arms it needs (``done``)."""
        return []

    def pads_window(self, encoding: Mapping) -> bool:
        """Whether its recordings sit in the sample window as they are (so a window shorter than
        they are cuts them): not for depth frames spread over the window."""
        return self.name != "depth" or encoding.get("depth", {}).get("timing", "start") == "start"


class FusionArm(Arm):
    """Both modalities: the two feature extractors of the single arms, joined by a dense head;
    the extractors start from trained event and depth runs (``arm.init``), frozen or not."""

    needs = ("event", "depth")

    def build(self, cfg, input_shapes, n_classes):
        neurons = _neurons(cfg["neuron"])  # resolved once: the extractors and the head share them
        ev, dp = (_scnn(cfg, s, n_classes, neurons) for s in input_shapes)
        params, dropout, norm = neurons
        return FusionSCNN(ev, dp, n_classes, hidden=int(cfg["topology"]["dense"]), params=params, dropout=dropout,
                          norm=norm)

    def initialise(self, model, cfg, classes, resolve):
        init, tags = cfg["arm"]["init"], {}
        if init["source"] not in ("arms", "scratch"):
            raise ConfigError("arm.init.source", init["source"], "choose arms or scratch")
        if init["source"] == "arms":
            where = {**cfg["tracking"], "experiment": init["experiment"] or cfg["tracking"]["experiment"]}
            ckpts = {}
            for m in self.needs:
                if init[m] is None:
                    raise ConfigError(f"arm.init.{m}", None, "name a run id, a model.pt or latest "
                                                             "(or set arm.init.source=scratch)")
                path, source = resolve(init[m], m, where)
                ckpts[m] = load_checkpoint(path)
                tags[INIT_TAG_PREFIX + m] = source
            init_fusion(model, ckpts["event"], ckpts["depth"], classes)
        model.freeze_extractors(bool(cfg["arm"]["freeze_extractors"]))
        return tags

    def pipeline_overrides(self, done):
        return ["arm.init.source=arms", *(f"arm.init.{m}={done[m]}" for m in self.needs)]


_ARMS: dict[str, Arm] = {"event": Arm("event", ("event",)), "depth": Arm("depth", ("depth",)),
                         "fusion": FusionArm("fusion", ("event", "depth"))}


def arm(name: str) -> Arm:
    if str(name) not in _ARMS:
        raise ConfigError("arm.name", str(name), f"choose one of {list(ARMS)}")
    return _ARMS[str(name)]


def modalities(name: str) -> tuple[str, ...]:
    return arm(name).modalities


def encoders(encoding: Mapping, arm_name: str) -> list:
    """One encoder per input of the arm, in the order the network takes them, each the one its
    ``encoding.<modality>.name`` names."""
    return [make_encoder(encoding, m) for m in modalities(arm_name)]


class SpikeCache:
    """Deterministic encodings kept in memory, bit-packed where they are 0/1 (8x smaller than
    uint8), up to ``limit_mib`` for all the datasets that share it. Past the limit the rest are
    encoded every epoch, as without a cache: a paper-scale DVS-Gesture run (2 x 128 x 128 x 2000
    steps, 8 MB a sample packed) would otherwise hold its whole training set, 9 GB."""

    def __init__(self, limit_mib: float = 1024, context: str = ""):
        self.limit = int(float(limit_mib) * 2**20)
        self.used = 0
        self.full = False
        self.store: dict = {}
        self.context = context  # what the spikes were encoded from: the data and encoding configs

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


_SHARED: SpikeCache | None = None


def shared_spike_cache(limit_mib: float, context: str) -> SpikeCache:
    """The process's spike cache for ``context`` (a fingerprint of the data and encoding configs):
    the runs of one study trial (its subject folds) and of one confirmed config (its seeds and
    folds) run one after another in a process and encode the same recordings the same way, so the
    first run's encodings serve the others. A new context replaces the old one (one is kept)."""
    global _SHARED
    if _SHARED is None or _SHARED.context != context or _SHARED.limit != int(float(limit_mib) * 2**20):
        _SHARED = SpikeCache(limit_mib, context)
    return _SHARED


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
        self.digests: list[bytes | None] = [None] * len(self.recordings)

    def __len__(self) -> int:
        return len(self.recordings)

    def _digest(self, i: int) -> bytes:
        """A hash of the recording's content (what the encoders read), computed once."""
        if self.digests[i] is None:
            r, h = self.recordings[i], hashlib.blake2b(digest_size=16)
            h.update(repr((r.duration_us, r.event_size, r.fps)).encode())
            for a in (r.events, r.depth, r.depth_t_us):
                h.update(b"-" if a is None else repr((a.dtype.str, a.shape)).encode() + np.ascontiguousarray(a).data)
            self.digests[i] = h.digest()
        return self.digests[i]

    def spikes(self, i: int, k: int) -> np.ndarray:
        """Input ``k`` of recording ``i`` as uint8 (C, H, W, T), unaugmented."""
        key = (self._digest(i), k)  # the same recording gives the same key in every split and run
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


def _neurons(neuron: Mapping):
    return neuron_params(neuron), float(neuron["dropout"]), _norm(neuron)


def _scnn(cfg: Mapping, shape, n_classes: int, neurons=None) -> SCNN:
    params, dropout, norm = neurons or _neurons(cfg["neuron"])
    return SCNN(tuple(shape[:3]), n_classes, cfg["topology"], params, dropout=dropout, norm=norm)


def build_model(cfg: Mapping, input_shapes: Sequence[tuple[int, ...]], n_classes: int) -> torch.nn.Module:
    """The arm's network, sized from its input shapes (C, H, W, T)."""
    return arm(cfg["arm"]["name"]).build(cfg, input_shapes, n_classes)


def save_checkpoint(path: Path, model: torch.nn.Module, arm: str, input_shapes, classes,
                    cfg: Mapping | None = None) -> Path:
    """The trained weights with what it takes to run them on their own: the arm, input shapes,
    classes, and (from ``cfg``) the encoding's time step and sample length, the neuron and the
    topology, so that streaming and NIR export use the run's real time step. Plain types only
    (loaded with ``weights_only=True``)."""
    extra = {}
    if cfg is not None:
        from omegaconf import OmegaConf

        def plain(node):
            return OmegaConf.to_container(node, resolve=True) if not isinstance(node, dict) else dict(node)

        extra = {
            "encoding": {"dt_ms": float(cfg["encoding"]["dt_ms"]), "sample_ms": float(cfg["encoding"]["sample_ms"]),
                         "sensor_sizes": [[int(s[2]), int(s[1])] for s in input_shapes]},  # (width, height)
            "neuron": _plain_values(plain(cfg["neuron"])),
            "topology": _plain_values(plain(cfg["topology"])),
        }
    try:
        torch.save(
            {
                "arm": str(arm),  # a plain str: weights_only loading refuses the schema's enum
                "input_shapes": [list(s) for s in input_shapes],
                "classes": list(classes),
                **extra,
                "state_dict": model.state_dict(),
            },
            path,
        )
    except RuntimeError as exc:  # torch says "iostream error" on a full disk: name the cause
        import errno
        import shutil

        if shutil.disk_usage(Path(path).parent).free < 16 * 2**20:
            raise OSError(errno.ENOSPC, "No space left on device", str(path)) from exc
        raise
    return path


def load_model(run: str, tracking_uri: str | None = None) -> torch.nn.Module:
    """A logged run's trained network, safe to load from an untrusted store: the architecture
    comes from the run's plain ``config.yaml`` (YAML, no objects) and the weights from its
    ``model.pt`` read with ``weights_only=True``, so nothing in the artifacts can run code
    (``mlflow.pytorch.load_model`` unpickles with whatever module the artifact names).
    ``run``: a run id or ``runs:/<run id>``."""
    import tempfile

    from mlflow.tracking import MlflowClient

    from snnstudy.data.readers import DataFormatError
    from snnstudy.records import CHECKPOINT_ARTIFACT, CONFIG_ARTIFACT

    run_id = run.removeprefix("runs:/").split("/")[0]
    where = f"runs:/{run_id}/{CONFIG_ARTIFACT}"
    c = MlflowClient(tracking_uri)
    with tempfile.TemporaryDirectory() as tmp:
        try:
            text = Path(c.download_artifacts(run_id, CONFIG_ARTIFACT, tmp)).read_text()
            ckpt = load_checkpoint(c.download_artifacts(run_id, CHECKPOINT_ARTIFACT, tmp))
        except OSError as exc:
            raise ValueError(f"run {run_id}: cannot read its {CONFIG_ARTIFACT} and {CHECKPOINT_ARTIFACT}: {exc}") from None
        except UnicodeDecodeError as exc:
            raise DataFormatError(where, f"not text ({exc.reason} at byte {exc.start})") from None
    cfg = _run_config(text, where)
    if cfg["arm"]["name"] != ckpt["arm"]:
        raise DataFormatError(where, f"arm.name={cfg['arm']['name']!r:.80}, but {CHECKPOINT_ARTIFACT} has "
                                     f"arm={ckpt['arm']!r:.80}")
    model = _network(cfg, ckpt, where, f"runs:/{run_id}/{CHECKPOINT_ARTIFACT}")
    model.classes = list(ckpt["classes"])
    return model.eval()


def _run_config(text: str, where: str) -> dict:
    """A run's config.yaml as YAML's plain types (no aliases, no resolver run), a mapping whose
    ``arm.name`` is text; anything else a DataFormatError naming ``where`` and the key."""
    from snnstudy.data.readers import DataFormatError
    from snnstudy.plain_yaml import plain_yaml

    def refuse(key: str, why: str):
        raise DataFormatError(where, f"{key}: {why}" if key else why)

    cfg = plain_yaml(text, refuse)
    if not isinstance(cfg, dict):
        refuse("", f"not a mapping of config sections (a YAML {type(cfg).__name__})")
    if not isinstance(cfg.get("arm"), dict):
        refuse("arm", "missing" if cfg.get("arm") is None else f"a {type(cfg['arm']).__name__}, not a mapping")
    if not isinstance(cfg["arm"].get("name"), str):
        refuse("arm.name", f"must be the arm's name, not {cfg['arm'].get('name')!r:.80}")
    return cfg


def _plain_values(d):
    """Enum members (the schema's choices) as their names: weights_only loading takes plain types."""
    import enum

    if isinstance(d, dict):
        return {str(k): _plain_values(v) for k, v in d.items()}
    if isinstance(d, list | tuple):
        return [_plain_values(v) for v in d]
    return d.name if isinstance(d, enum.Enum) else d


def model_from_checkpoint(path: str | Path) -> torch.nn.Module:
    """The network of a checkpoint on its own (no run config): eval mode, with ``classes`` and
    ``encoding`` (``dt_ms``, ``sample_ms``) attributes. Checkpoints from before the encoding was
    stored are refused in one line."""
    ckpt = load_checkpoint(path)
    from snnstudy.data.readers import DataFormatError

    if not all(k in ckpt for k in ("encoding", "neuron", "topology")):
        raise DataFormatError(Path(path), "written before checkpoints kept their encoding, neuron and topology: "
                                          "load it with arms.load_model(run) instead")
    for key in ("encoding", "neuron", "topology"):
        if not isinstance(ckpt[key], dict):
            raise DataFormatError(Path(path), f"its {key} is a {type(ckpt[key]).__name__}, not a mapping")
    cfg = {"arm": {"name": ckpt["arm"]}, "neuron": ckpt["neuron"], "topology": ckpt["topology"]}
    model = _network(cfg, ckpt, path, path)
    model.classes = list(ckpt["classes"])
    model.encoding = dict(ckpt["encoding"])
    return model.eval()


def _network(cfg: Mapping, ckpt: dict, cfg_file, ckpt_file) -> torch.nn.Module:
    """The network ``cfg`` (read from ``cfg_file``) describes, with the weights of ``ckpt`` (read
    from ``ckpt_file``). Both are untrusted: the config may only use plugins already loaded, and the
    shapes its sizes give every weight must be those of the weights the checkpoint holds before a
    real one is allocated (else a few bytes could declare a layer of many GB)."""
    from snnstudy.data.readers import DataFormatError
    from snnstudy.registry import from_file

    shapes, classes = ckpt.get("input_shapes"), ckpt.get("classes")
    if not isinstance(classes, list) or not classes:
        raise DataFormatError(ckpt_file, f"classes must be a non-empty list, not {classes!r:.80}")
    if not isinstance(shapes, list) or not all(
            isinstance(s, list) and len(s) == 4 and all(type(v) is int and v > 0 for v in s) for s in shapes):
        raise DataFormatError(ckpt_file, f"input_shapes must be a list of (C, H, W, T) positive integers, "
                                         f"not {shapes!r:.80}")
    shapes = [tuple(s) for s in shapes]
    try:
        inputs = len(modalities(cfg["arm"]["name"]))
        if len(shapes) != inputs:
            raise ValueError(f"input_shapes has {len(shapes)} entries, but its arm takes {inputs}")
        with from_file(cfg_file), torch.device("meta"):  # shapes only: no memory behind them
            want = build_model(cfg, shapes, len(classes)).state_dict()
    except DataFormatError:
        raise
    except (ValueError, TypeError, KeyError, AttributeError, RuntimeError) as exc:  # a value no network has
        raise DataFormatError(cfg_file, f"does not describe a network: {type(exc).__name__}: {first_line(exc)}") \
            from None
    got = ckpt["state_dict"]  # tensors (load_checkpoint checked), held by the file
    for key, weight in want.items():
        if key not in got or got[key].shape != weight.shape:
            found = tuple(got[key].shape) if key in got else "missing"
            raise DataFormatError(ckpt_file, f"state_dict[{key!r}] is {found}, but the network its topology and "
                                             f"input_shapes describe has {tuple(weight.shape)} there")
    extra = sorted(set(got) - set(want), key=str)
    if extra:
        raise DataFormatError(ckpt_file, f"state_dict[{extra[0]!r}] is not a weight of the network its topology "
                                         f"describes")
    with from_file(cfg_file):
        model = build_model(cfg, shapes, len(classes))
    try:
        model.load_state_dict(got)
    except (RuntimeError, ValueError, TypeError) as exc:
        raise DataFormatError(ckpt_file, f"its state_dict does not load: {first_line(exc)}") from None
    return model


def streaming_from_checkpoint(path: str | Path, engine: str | None = None, threads: int | None = None):
    """A StreamingSCNN of a checkpoint's network at the time step it was trained with."""
    from snnstudy.model.stream import StreamingSCNN

    model = model_from_checkpoint(path)
    return StreamingSCNN(model, engine=engine, dt_ms=model.encoding["dt_ms"], threads=threads)


def nir_from_checkpoint(path: str | Path, out: str | Path) -> Path:
    """The checkpoint's network as a NIR graph whose dt is the run's time step."""
    from snnstudy import nir as nir_export

    model = model_from_checkpoint(path)
    return nir_export.export(model, out, dt=model.encoding["dt_ms"] / 1000.0)


def load_checkpoint(path: str | Path) -> dict:
    path = Path(path)
    from snnstudy.data.readers import DataFormatError  # one line naming the file, exit 1

    _check_stored(path)
    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # truncated, not a torch file, a pickle of anything but tensors (refused)
        raise DataFormatError(path, f"cannot read checkpoint: {first_line(exc)[:300]}") from None
    if not isinstance(ckpt, dict) or "state_dict" not in ckpt or "arm" not in ckpt:
        raise DataFormatError(path, "not an snnstudy checkpoint (no 'arm'/'state_dict' entries)")
    weights = ckpt["state_dict"]
    if not isinstance(weights, dict) or not all(isinstance(v, torch.Tensor) for v in weights.values()):
        raise DataFormatError(path, "its state_dict is not a mapping of tensors")
    # A tensor may be a view claiming more values than its storage holds (a stride of 0): what a
    # network loading these weights allocates must be held by the file itself.
    claims = {k: v.numel() * v.element_size() for k, v in weights.items()}
    if sum(claims.values()) > path.stat().st_size:
        key = max(claims, key=claims.get)
        raise DataFormatError(path, f"its state_dict claims {sum(claims.values())} bytes of weights "
                                    f"({claims[key]} in state_dict[{key!r}]), more than the file's "
                                    f"{path.stat().st_size}")
    return ckpt


def _check_stored(path: Path) -> None:
    """torch.save writes a zip whose records are stored as they are; torch.load would inflate a
    compressed one too (a few KB of zeros to MBs), so any other file is refused before it is read."""
    import zipfile

    from snnstudy.data.readers import DataFormatError

    try:
        with open(path, "rb") as f:
            zipped = f.read(4) == b"PK\x03\x04"
        if not zipped:
            raise DataFormatError(path, "cannot read checkpoint: not the zip file torch.save writes")
        with zipfile.ZipFile(path) as z:
            packed = [i.filename for i in z.infolist() if i.compress_type != zipfile.ZIP_STORED]
    except (OSError, zipfile.BadZipFile) as exc:
        raise DataFormatError(path, f"cannot read checkpoint: {first_line(exc)[:300]}") from None
    if packed:
        raise DataFormatError(path, f"cannot read checkpoint: its record {packed[0]!r} is compressed, which "
                                    f"torch.save never does")


def init_fusion(model: FusionSCNN, event_ckpt: dict, depth_ckpt: dict, classes: Sequence[str]) -> None:
    """Start the fusion extractors from trained single-modality arms."""
    for name, ckpt in (("event", event_ckpt), ("depth", depth_ckpt)):
        if ckpt["arm"] != name:
            raise ConfigError(f"arm.init.{name}", ckpt["arm"], f"names a checkpoint of the {ckpt['arm']} arm, "
                                                              f"not of the {name} arm")
        if list(ckpt["classes"]) != list(classes):
            raise ConfigError(f"arm.init.{name}", list(ckpt["classes"]),
                              f"was trained on these classes, but this run has {list(classes)}")
    model.load_extractors(event_ckpt["state_dict"], depth_ckpt["state_dict"])

