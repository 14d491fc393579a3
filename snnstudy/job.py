"""One job: load data, encode, build the arm, train, evaluate, and record it all in MLflow."""

from __future__ import annotations

import logging
import os
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torch.utils.data import DataLoader

from snnstudy import arms, plots, records, tracking
from snnstudy.data import Split, arm_data, data_label, load_dataset
from snnstudy.encoding import Augment, check_window
from snnstudy.errors import ConfigError
from snnstudy.exporters import ExportContext, export_all
from snnstudy.train import evaluate, fit, make_loss, measure_latency, pick_device, seed_everything
from snnstudy.validate import validate

log = logging.getLogger(__name__)


def _output_dir(cfg: DictConfig) -> Path:
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:  # not under @hydra.main (tests, compose API)
        out = Path(cfg.get("output_dir") or Path.cwd() / "outputs" / time.strftime("%Y-%m-%d/%H-%M-%S"))
        out.mkdir(parents=True, exist_ok=True)
        return out


def _task_overrides() -> list[str]:
    """The command line's overrides, when under ``@hydra.main`` (none for the compose API)."""
    try:
        from hydra.core.hydra_config import HydraConfig

        return list(HydraConfig.get().overrides.task)
    except ValueError:
        return []


def _latency(model, dataset, cfg: DictConfig, device: torch.device) -> tuple[dict, dict, dict]:
    """Batch-1 latency per sample (median and p95 of ``train.latency_samples`` samples, after a
    warm-up): the dense float network on its device, and for an event or depth network the
    event-driven exact engine a deployment runs (``EventSCNN``, CPU); with the thread count and
    load average they ran under. Returns (metrics, tags, {artifact name: times in ms})."""
    from snnstudy.model import SCNN, EventSCNN, as_exact, native
    from snnstudy.model.neuron_models import cuba_only

    n = int(cfg.train.latency_samples)
    tags = {records.LATENCY_THREADS_TAG: str(torch.get_num_threads()), records.ISA_TAG: native.isa(),
            records.LATENCY_LOAD_TAG: " ".join(f"{x:.2f}" for x in os.getloadavg())}
    dense = measure_latency(model, dataset, n, device)
    median = float(np.median(dense))
    metrics = {records.LATENCY_SAMPLE_MS: median, records.LATENCY_P95_MS: float(np.percentile(dense, 95)),
               records.LATENCY_REALTIME: float(cfg.encoding.sample_ms) / median}
    times = {records.LATENCY_ARTIFACT: dense}
    if isinstance(model, SCNN) and cuba_only(model):
        engine = EventSCNN(as_exact(model).cpu().eval())
        event = measure_latency(engine, dataset, n, torch.device("cpu"))
        metrics[records.LATENCY_EVENT_MS] = float(np.median(event))
        metrics[records.LATENCY_EVENT_P95_MS] = float(np.percentile(event, 95))
        ops = _synops(model, dataset, len(event))
        metrics[records.LATENCY_EVENT_SYNOPS] = ops
        if ops > 0:
            metrics[records.LATENCY_EVENT_NS_PER_SYNOP] = 1e6 * metrics[records.LATENCY_EVENT_MS] / ops
        tags[records.LATENCY_EVENT_BACKEND_TAG] = engine.backend
        times[records.LATENCY_EVENT_ARTIFACT] = event
    return metrics, tags, times


def _synops(model, dataset, n: int) -> float:
    """Mean effective synaptic operations per sample of the event engine on the samples it was
    timed on (the first ``n``)."""
    from snnstudy.model import as_exact, synops

    net = as_exact(model).cpu().eval()
    counts = [synops.count(net, torch.as_tensor(dataset[i][0])[None]).total for i in range(n)]
    return float(np.mean(counts)) if counts else 0.0


#: The params a logged model's page shows: what it is and how it was trained.
MODEL_PAGE_PARAMS = ("arm.", "data.name", "encoding.dt_ms", "encoding.sample_ms", "neuron.", "topology.",
                     "train.lr", "train.epochs", "train.seed", "train.optimizer")


def _spike_context(cfg: DictConfig, data_cfg) -> str:
    """What a run's spikes are encoded from: the data (but not which subjects validate) and the
    encoding (augmentation comes after the cache), with the arm's encoders."""
    from snnstudy.compose import fingerprint

    data = {k: v for k, v in OmegaConf.to_container(data_cfg, resolve=True).items() if k != "val_subjects"}
    enc = {k: v for k, v in OmegaConf.to_container(cfg.encoding, resolve=True).items() if k != "augment"}
    return fingerprint(OmegaConf.create({"data": data, "encoding": enc, "arm": str(cfg.arm.name)}), ())


def _figures(summary: dict, n_classes: int, sample_ms: float, tags: dict) -> list[str]:
    """The summary's figure lines: accuracy, then latency by engine and its conditions."""
    val = (f"val accuracy {100 * summary[records.VAL_ACCURACY]:.1f}%, " if records.VAL_ACCURACY in summary
           else "")
    if records.TEST_ACCURACY in summary:
        lines = [f"{val}test accuracy {100 * summary[records.TEST_ACCURACY]:.1f}% (chance {100 / n_classes:.1f}%), "
                 f"test loss {summary[records.TEST_LOSS]:.4f}"]
    else:
        lines = [f"{val}chance {100 / n_classes:.1f}%; no test accuracy (no test recordings)"]
    lat = f"latency per {sample_ms:.0f} ms sample, batch 1:"
    if records.LATENCY_EVENT_MS in summary:
        lat += (f" event engine ({tags.get(records.LATENCY_EVENT_BACKEND_TAG)}) "
                f"{summary[records.LATENCY_EVENT_MS]:.1f} ms (p95 {summary[records.LATENCY_EVENT_P95_MS]:.1f}"
                + (f"; {summary[records.LATENCY_EVENT_SYNOPS] / 1e6:.1f} M synops, "
                   f"{summary[records.LATENCY_EVENT_NS_PER_SYNOP]:.2f} ns each"
                   if records.LATENCY_EVENT_NS_PER_SYNOP in summary else "") + "),")
    lat += (f" dense float {summary[records.LATENCY_SAMPLE_MS]:.1f} ms (p95 {summary[records.LATENCY_P95_MS]:.1f}, "
            f"x{summary[records.LATENCY_REALTIME]:.1f} real time)")
    lines.append(lat)
    lines.append(f"  on {tags[records.LATENCY_THREADS_TAG]} threads, kernels {tags[records.ISA_TAG]}, "
                 f"load average {tags[records.LATENCY_LOAD_TAG]}")
    return lines


@dataclass
class _Data:
    """A run's data, encoded for its arm: the split, the datasets and their loaders."""

    cfg: DictConfig  # the arm's data config
    split: Split
    train: arms.ArmDataset
    val: arms.ArmDataset | None
    test: arms.ArmDataset
    loaders: dict[str, DataLoader | None]
    shapes: list[tuple[int, ...]]

    @property
    def n_classes(self) -> int:
        return len(self.split.classes)

    def scored(self) -> tuple[str, arms.ArmDataset, DataLoader]:
        """The test split scores the final model; without one (a release's training half) validation does."""
        if self.loaders["test"] is not None:
            return "test", self.test, self.loaders["test"]
        return "val", self.val, self.loaders["val"]


def _check_split(split: Split, arm: arms.Arm, data_cfg) -> None:
    if split.skipped:
        log.warning("data: %d file(s) skipped (listed in the run's skipped_files.txt), e.g. %s",
                    len(split.skipped), split.skipped[0])
    missing = set(arm.modalities) - set(split.modalities)
    if missing:
        raise ConfigError("arm.name", arm.name, f"needs {sorted(missing)} data, which data={data_cfg.name} does not have")
    if not split.test and not split.val:
        raise ConfigError("data.val_subjects", [], f"data.root={data_cfg.get('root')} has no test recordings: "
                                                   f"nothing to score; name a training subject here")
    if not split.test:
        print(f"data: no test recordings (the test subjects {list(data_cfg.get('test_subjects') or [])} are "
              f"missing under data.root={data_cfg.get('root')}): scoring validation subjects "
              f"{sorted({r.subject for r in split.val})} only, no test accuracy", flush=True)


def load_data(cfg: DictConfig, arm: arms.Arm, progress: bool = True) -> _Data:
    """Step 1: the arm's recordings, split, encoded (through the spike cache) and batched."""
    data_cfg = arm_data(cfg.data, arm.name)
    split = load_dataset(data_cfg, cfg.cache_dir, progress=progress)
    _check_split(split, arm, data_cfg)
    encs = arms.encoders(cfg.encoding, arm.name)
    cache = (arms.shared_spike_cache(cfg.encoding.get("cache_spikes_mib", 1024), _spike_context(cfg, data_cfg))
             if cfg.encoding.get("cache_spikes", False) else None)
    seed, bs = int(cfg.train.seed), int(cfg.train.batch_size)
    train = arms.ArmDataset(split.train, encs, cache, Augment.from_config(cfg.encoding), seed)
    test = arms.ArmDataset(split.test, encs, cache)
    val = arms.ArmDataset(split.val, encs, cache) if split.val else None
    loaders = {"train": DataLoader(train, batch_size=bs, shuffle=True, generator=torch.Generator().manual_seed(seed)),
               "test": DataLoader(test, batch_size=bs, shuffle=False) if len(test) else None,
               "val": DataLoader(val, batch_size=bs, shuffle=False) if val is not None else None}
    data = _Data(data_cfg, split, train, val, test, loaders, train.input_shapes())
    if arm.pads_window(cfg.encoding):
        recordings = [*split.train, *split.val, *split.test]
        too_long = check_window(float(cfg.encoding.sample_ms), [r.duration_us / 1e3 for r in recordings],
                                sum(int(np.prod(s)) for s in data.shapes))
        if too_long:
            log.warning("%s", too_long)
    return data


def build(cfg: DictConfig, arm: arms.Arm, data: _Data, device: torch.device) -> tuple[torch.nn.Module, dict]:
    """Step 2: the arm's network, started where the config says; with the tags that say where."""
    model = arm.build(cfg, data.shapes, data.n_classes)
    tags = arm.initialise(model, cfg, data.split.classes, tracking.resolve_checkpoint)
    return model.to(device), tags


def _train(rec, model, cfg: DictConfig, data: _Data, device, on_epoch, progress: bool):
    """Step 3: train, every epoch's metrics recorded (``on_epoch`` may prune); the history and the
    last step logged."""
    last_step = [0]

    def epoch_done(epoch, metrics):
        rec.log_metrics(metrics, step=epoch)
        last_step[0] = epoch
        if on_epoch is not None:
            on_epoch(epoch, metrics)

    history = fit(model, data.loaders["train"], data.loaders["test"], cfg.train, device, on_epoch=epoch_done,
                  progress=progress, val_loader=data.loaders["val"])
    return history, last_step[0]


def export(rec, model, cfg: DictConfig, out: Path, sample_inputs, flat: dict) -> dict[str, str]:
    """Step 4: the model in every format that can hold it (snnstudy.exporters); the others, with why."""
    page = {k: v for k, v in flat.items() if k.startswith(MODEL_PAGE_PARAMS)}
    ctx = ExportContext(out, float(cfg.encoding.dt_ms) / 1000.0, sample_inputs, page)
    return export_all(rec, model, ctx)


def _score(rec, model, history, cfg: DictConfig, data: _Data, device, arm: str, last_step: int):
    """Step 5: the final model scored (confusion, predictions) and timed; the run's summary figures."""
    scored, scored_ds, scored_loader = data.scored()
    # The last epoch evaluated the final model already: its labels and predictions are reused.
    final = history.last.get(scored) or evaluate(model, scored_loader, make_loss(cfg.train), device)
    cm = plots.confusion_matrix(final["y_true"], final["y_pred"], data.n_classes)
    rec.log_figure(plots.confusion_figure(cm, data.split.classes, f"{arm} arm, {scored}"), records.CONFUSION_PNG)
    rec.log_figure(plots.accuracy_figure(history, data.n_classes, f"{arm} arm"), records.ACCURACY_PNG)
    rec.log_text("\n".join(",".join(map(str, row)) for row in cm), records.CONFUSION_CSV)
    predictions = _predictions(history.last, {"val": data.split.val, "test": data.split.test})
    if predictions:
        rec.log_text(predictions_csv(predictions), records.PREDICTIONS_CSV)

    latency, conditions, times = _latency(model, scored_ds, cfg, device)
    for artifact, values in times.items():
        rec.log_text("\n".join(f"{t:.4f}" for t in values), artifact)
    summary = {
        **{k: history[-1][k] for k in (records.VAL_ACCURACY, records.VAL_LOSS) if k in history[-1]},
        **({records.TEST_ACCURACY: final["accuracy"], records.TEST_LOSS: final["loss"]} if scored == "test" else {}),
        **latency,
    }
    rec.log_metrics(latency, of_model=True)  # measured once: no epoch step
    # the final accuracies on the model's page too: the last epoch's points again (same step
    # and value, so the curves do not change), now linked to the logged model
    final_acc = {k: v for k, v in summary.items() if k in (records.VAL_ACCURACY, records.TEST_ACCURACY)}
    if rec.model_id and final_acc:
        rec.log_metrics(final_acc, step=last_step, of_model=True)
    rec.set_tags(conditions)
    log.info("arm=%s done: %s accuracy %.1f%% (chance %.1f%%), %.1f ms per %.0f ms sample (x%.1f real time); run %s",
             arm, scored, 100 * final["accuracy"], 100 / data.n_classes, summary[records.LATENCY_SAMPLE_MS],
             float(cfg.encoding.sample_ms), summary[records.LATENCY_REALTIME], rec.run_id)
    return summary, conditions, predictions


def _setup(cfg: DictConfig) -> torch.device:
    seed_everything(int(cfg.train.seed))
    if cfg.train.get("num_threads"):
        torch.set_num_threads(int(cfg.train.num_threads))
    device = pick_device(cfg.train.device)
    tracking.client(cfg.tracking.uri)  # a store out of reach stops the run before the data loads
    return device


def _tags(cfg: DictConfig, arm: str, data: _Data, init_tags: dict, extra_tags: dict | None) -> dict:
    tags = {records.ARM_TAG: arm, records.KIND_TAG: "run", records.DATA_TAG: data_label(data.cfg),
            records.CLASSES_TAG: str(data.n_classes), **tracking.provenance(), **init_tags, **(extra_tags or {})}
    if cfg.tracking.get("best_of"):
        tags[records.BEST_OF_TAG] = str(cfg.tracking.best_of)
    return tags


def run(cfg: DictConfig, output_dir: str | Path | None = None, progress: bool = True,
        on_epoch=None, parent_run_id: str | None = None, extra_tags: dict | None = None,
        on_start=None, run_name: str | None = None) -> dict:
    """Train and record one arm: data -> network -> train and record -> export -> score. Returns
    the final metrics (and the MLflow run id).

    ``on_epoch(epoch, metrics)`` may raise ``tracking.StoppedEarly`` to prune the run;
    ``on_start(run_id)`` learns the MLflow run id as soon as it exists. A run of its own (no
    ``parent_run_id``: not a study trial or a pipeline step) ends by printing its summary.
    """
    validate(cfg)  # every value, before any data is loaded or record made
    out = Path(output_dir) if output_dir else _output_dir(cfg)
    out.mkdir(parents=True, exist_ok=True)
    arm = arms.arm(cfg.arm.name)
    device = _setup(cfg)
    data = load_data(cfg, arm, progress)
    log.info("arm=%s: %d train / %d val / %d test recordings, %d classes, inputs %s on %s", arm.name,
             len(data.train), len(data.split.val), len(data.test), data.n_classes, data.shapes, device)
    model, init_tags = build(cfg, arm, data, device)

    resolved = OmegaConf.to_container(cfg, resolve=True)
    (out / records.CONFIG_ARTIFACT).write_text(tracking.redact(OmegaConf.to_yaml(resolved)))
    name = run_name or cfg.tracking.run_name or tracking.run_name(arm.name, data_label(data.cfg), _task_overrides())
    with tracking.Run(cfg.tracking, _tags(cfg, arm.name, data, init_tags, extra_tags), tracking.flatten(resolved),
                      run_name=name, parent_run_id=parent_run_id) as rec:
        if on_start is not None:
            on_start(rec.run_id)
        rec.log_artifact(out / records.CONFIG_ARTIFACT)
        rec.log_text("\n".join(data.split.classes), records.CLASSES_ARTIFACT)
        if data.split.skipped:
            rec.log_text("\n".join(data.split.skipped), records.SKIPPED_ARTIFACT)
            rec.set_tags({records.SKIPPED_TAG: str(len(data.split.skipped))})
        history, last_step = _train(rec, model, cfg, data, device, on_epoch, progress)
        ckpt = arms.save_checkpoint(out / records.CHECKPOINT_ARTIFACT, model, arm.name, data.shapes,
                                    data.split.classes, cfg)
        if cfg.tracking.log_model:
            rec.log_artifact(ckpt)
            export(rec, model, cfg, out, data.train[0][:-1], tracking.flatten(resolved))
        summary, conditions, predictions = _score(rec, model, history, cfg, data, device, arm.name, last_step)
    if parent_run_id is None:
        title = f"{arm.name} run {rec.run_name!r} finished"
        figures = _figures(summary, data.n_classes, float(cfg.encoding.sample_ms), conditions)
        print("\n".join(tracking.summary_lines(title, figures, out, rec.run_id, cfg.tracking.uri, rec.experiment_id)),
              flush=True)
    return {**summary, "run_id": rec.run_id, "history": history, "checkpoint": str(ckpt), "predictions": predictions}


def _predictions(last: dict, recordings: dict) -> dict[str, list[tuple[str, int, int]]]:
    """The final epoch's (recording key, label, prediction) per scored split: a study's verdict
    pairs two configs recording by recording."""
    out = {}
    for split, recs in recordings.items():
        ev = last.get(split)
        if not recs or not ev or len(ev["y_true"]) != len(recs):
            continue
        out[split] = [(records.recording_key(r.subject, int(y), r.trial), int(y), int(p))
                      for r, y, p in zip(recs, ev["y_true"], ev["y_pred"], strict=True)]
    return out


def predictions_csv(predictions: dict) -> str:
    rows = ["split,recording,label,prediction"]
    rows += [f"{split},{key},{y},{p}" for split, items in predictions.items() for key, y, p in items]
    return "\n".join(rows) + "\n"


def read_predictions_csv(text: str) -> dict[str, dict[str, bool]]:
    """predictions.csv as {split: {recording key: correct}}; a malformed row is a ValueError."""
    out: dict[str, dict[str, bool]] = {}
    lines = text.splitlines()
    if not lines or lines[0].strip() != "split,recording,label,prediction":
        raise ValueError(f"not a {records.PREDICTIONS_CSV} (header {lines[0][:80] if lines else ''!r})")
    for n, line in enumerate(lines[1:], 2):
        parts = line.strip().split(",")
        if len(parts) != 4:
            raise ValueError(f"{records.PREDICTIONS_CSV} line {n}: expected 4 fields")
        split, key, y, p = parts
        out.setdefault(split, {})[key] = int(y) == int(p)
    return out
