"""One job: load data, encode, build the arm, train, evaluate, and record it all in MLflow."""

from __future__ import annotations

import logging
import time
from pathlib import Path

import numpy as np
import torch
from omegaconf import DictConfig, OmegaConf
from torch.utils.data import DataLoader

from snnstudy import arms, plots, records, tracking
from snnstudy.data import load_dataset
from snnstudy.schema import validate
from snnstudy.train import evaluate, fit, make_loss, measure_latency, pick_device, seed_everything

log = logging.getLogger(__name__)


def _output_dir(cfg: DictConfig) -> Path:
    try:
        from hydra.core.hydra_config import HydraConfig

        return Path(HydraConfig.get().runtime.output_dir)
    except ValueError:  # not under @hydra.main (tests, compose API)
        out = Path(cfg.get("output_dir") or Path.cwd() / "outputs" / time.strftime("%Y-%m-%d/%H-%M-%S"))
        out.mkdir(parents=True, exist_ok=True)
        return out


def arm_data(data: DictConfig, arm: str) -> DictConfig:
    """The data config of one arm. ``name: per_arm`` (data=paper) holds one per arm, under one
    ``root``; it is checked here so a missing download is named before anything is decoded."""
    if data.name != "per_arm":
        return data
    if arm not in data:
        raise ValueError(f"data={data.get('label', 'per_arm')} has no data for arm={arm} (has "
                         f"{[k for k in ('event', 'depth', 'fusion') if k in data]})")
    layout = dict(data.layout)
    where = "\n".join(f"  <root>/{folder}/  {what}" for folder, what in layout.items())
    if not data.root:
        raise ValueError(f"data.root is not set. data={data.get('label', 'per_arm')} reads the paper's datasets; "
                         f"download them and put them in one folder as\n{where}\nthen pass data.root=<that "
                         f"folder> (or set SNNSTUDY_DATA_ROOT). To run the recipe on the embedded dataset "
                         f"instead: data=synthetic")
    root = Path(str(data.root)).expanduser()
    needed = [str(f) for f in data.get("needs", {}).get(arm, layout)]
    missing = [f for f in needed if not (root / f).exists()]
    if missing:
        raise FileNotFoundError(f"data.root={root}: missing {', '.join(f'{root / f}/' for f in missing)} for "
                                f"arm={arm}. Download:\n" + "\n".join(f"  <root>/{f}/  {layout[f]}" for f in missing))
    return data[arm]


def _data_label(data: DictConfig) -> str:
    if data.name == "multi":
        names = "+".join(str(s.name) for s in data.sources)
        return f"{names} ({data.vocabulary})"
    return str(data.name) + (f" ({data.vocabulary})" if data.get("vocabulary") else "")


def run(cfg: DictConfig, output_dir: str | Path | None = None, progress: bool = True,
        on_epoch=None, parent_run_id: str | None = None, extra_tags: dict | None = None,
        on_start=None, run_name: str | None = None) -> dict:
    """Train and record one arm; returns the final metrics (and the MLflow run id).

    ``on_epoch(epoch, metrics)`` may raise ``tracking.StoppedEarly`` to prune the run;
    ``on_start(run_id)`` learns the MLflow run id as soon as it exists.
    """
    validate(cfg)  # every value, before any data is loaded or record made
    out = Path(output_dir) if output_dir else _output_dir(cfg)
    out.mkdir(parents=True, exist_ok=True)
    arm = cfg.arm.name
    arms.modalities(arm)  # fail fast on an unknown arm
    seed_everything(int(cfg.train.seed))
    if cfg.train.get("num_threads"):
        torch.set_num_threads(int(cfg.train.num_threads))
    device = pick_device(cfg.train.device)

    data_cfg = arm_data(cfg.data, arm)
    split = load_dataset(data_cfg, cfg.cache_dir, progress=progress)
    if split.skipped:
        log.warning("data: %d file(s) skipped (listed in the run's skipped_files.txt), e.g. %s",
                    len(split.skipped), split.skipped[0])
    missing = set(arms.modalities(arm)) - set(split.modalities)
    if missing:
        raise ValueError(f"arm={arm} needs {sorted(missing)} data, which data={data_cfg.name} does not have")
    encs = arms.encoders(cfg.encoding, arm)
    train_ds, test_ds = arms.ArmDataset(split.train, encs), arms.ArmDataset(split.test, encs)
    shapes = train_ds.input_shapes()
    n_classes = len(split.classes)
    log.info("arm=%s: %d train / %d test recordings, %d classes, inputs %s on %s",
             arm, len(train_ds), len(test_ds), n_classes, shapes, device)

    model = arms.build_model(cfg, shapes, n_classes)
    init_tags = {}
    if arm == "fusion":
        init = cfg.arm.init
        if init.source not in ("arms", "scratch"):
            raise ValueError(f"arm.init.source={init.source!r}: choose arms or scratch")
        if init.source == "arms":
            where = {**cfg.tracking, "experiment": init.experiment or cfg.tracking.experiment}
            ckpts = {}
            for m in ("event", "depth"):
                if init[m] is None:
                    raise ValueError(f"arm.init.{m} is null: name a run id, a model.pt or latest "
                                     f"(or set arm.init.source=scratch)")
                path, source = tracking.resolve_checkpoint(init[m], m, where)
                ckpts[m] = arms.load_checkpoint(path)
                init_tags[records.INIT_TAG_PREFIX + m] = source
            arms.init_fusion(model, ckpts["event"], ckpts["depth"], split.classes)
        model.freeze_extractors(bool(cfg.arm.freeze_extractors))
    model.to(device)

    gen = torch.Generator().manual_seed(int(cfg.train.seed))
    bs = int(cfg.train.batch_size)
    train_loader = DataLoader(train_ds, batch_size=bs, shuffle=True, generator=gen)
    test_loader = DataLoader(test_ds, batch_size=bs, shuffle=False)

    resolved = OmegaConf.to_container(cfg, resolve=True)
    (out / "config.yaml").write_text(tracking.redact(OmegaConf.to_yaml(resolved)))
    tags = {records.ARM_TAG: arm, records.KIND_TAG: "run", records.DATA_TAG: _data_label(data_cfg),
            records.CLASSES_TAG: str(n_classes), **tracking.provenance(), **init_tags, **(extra_tags or {})}
    with tracking.Run(cfg.tracking, tags, tracking.flatten(resolved),
                      run_name=run_name or cfg.tracking.run_name or arm, parent_run_id=parent_run_id) as rec:
        if on_start is not None:
            on_start(rec.run_id)
        rec.log_artifact(out / "config.yaml")
        rec.log_text("\n".join(split.classes), "classes.txt")
        if split.skipped:
            rec.log_text("\n".join(split.skipped), "skipped_files.txt")
            rec.set_tags({records.SKIPPED_TAG: str(len(split.skipped))})

        def epoch_done(epoch, metrics):
            rec.log_metrics(metrics, step=epoch)
            if on_epoch is not None:
                on_epoch(epoch, metrics)

        history = fit(model, train_loader, test_loader, cfg.train, device, on_epoch=epoch_done,
                      progress=progress)
        ckpt = arms.save_checkpoint(out / "model.pt", model, arm, shapes, split.classes)
        if cfg.tracking.log_model:
            rec.log_artifact(ckpt)
            from snnstudy import netx

            if netx.exportable(model):  # Lava netx HDF5 (fusion has no netx form)
                rec.log_artifact(netx.export(model, out / "model.net"))

        final = evaluate(model, test_loader, make_loss(cfg.train), device)
        cm = plots.confusion_matrix(final["y_true"], final["y_pred"], n_classes)
        rec.log_figure(plots.confusion_figure(cm, split.classes, f"{arm} arm, test"), "confusion_matrix.png")
        rec.log_figure(plots.accuracy_figure(history, n_classes, f"{arm} arm"), "accuracy.png")
        rec.log_text("\n".join(",".join(map(str, row)) for row in cm), "confusion_matrix.csv")

        times = measure_latency(model, test_ds, int(cfg.train.latency_samples), device)
        rec.log_text("\n".join(f"{t:.4f}" for t in times), "latency_ms.txt")
        sample_ms = float(cfg.encoding.sample_ms)
        summary = {
            "test/accuracy": final["accuracy"],
            "test/loss": final["loss"],
            "latency/sample_ms": float(times.mean()),
            "latency/p95_sample_ms": float(np.percentile(times, 95)),
            "latency/realtime_factor": sample_ms / float(times.mean()),
        }
        rec.log_metrics({k: v for k, v in summary.items() if k.startswith("latency/")}, step=len(history))
        log.info("arm=%s done: test accuracy %.1f%% (chance %.1f%%), %.1f ms per %.0f ms sample (x%.1f real time); run %s",
                 arm, 100 * final["accuracy"], 100 / n_classes, summary["latency/sample_ms"], sample_ms,
                 summary["latency/realtime_factor"], rec.run_id)
    return {**summary, "run_id": rec.run_id, "history": history, "checkpoint": str(ckpt)}
