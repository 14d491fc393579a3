"""Training and evaluation of one network: epochs, metrics, latency. Knows nothing of tracking."""

from __future__ import annotations

import math
import random
import time
from collections.abc import Callable, Mapping

import numpy as np
import torch
from torch.utils.data import DataLoader

from snnstudy.errors import ConfigError, StopError
from snnstudy.model import SpikeRate, predict
from snnstudy.records import (
    TEST_ACCURACY,
    TEST_LOSS,
    TRAIN_ACCURACY,
    TRAIN_LOSS,
    VAL_ACCURACY,
    VAL_LOSS,
)
from snnstudy.registry import Registry


class NonFiniteLossError(StopError, RuntimeError):
    """The loss became NaN or infinite: the run cannot go on."""


def seed_everything(seed: int) -> None:
    random.seed(seed)
    np.random.seed(seed)
    torch.manual_seed(seed)


def pick_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    dev = torch.device(name)
    if dev.type == "cuda" and not torch.cuda.is_available():
        raise ConfigError("train.device", name, "CUDA is not available here; use auto or cpu")
    return dev


#: ``train.optimizer`` -> factory(params, train config) -> optimizer.
OPTIMIZERS: Registry[Callable] = Registry("optimizer", "train.optimizer")
#: ``train.schedule`` -> factory(optimizer, epochs) -> per-epoch lr scheduler, or None.
SCHEDULES: Registry[Callable] = Registry("schedule", "train.schedule")


@OPTIMIZERS.register("adam")
def _adam(params, cfg: Mapping) -> torch.optim.Optimizer:
    return torch.optim.Adam(params, lr=float(cfg["lr"]), weight_decay=float(cfg.get("weight_decay", 0.0)))


@OPTIMIZERS.register("adamw")
def _adamw(params, cfg: Mapping) -> torch.optim.Optimizer:
    return torch.optim.AdamW(params, lr=float(cfg["lr"]), weight_decay=float(cfg.get("weight_decay", 0.0)))


@OPTIMIZERS.register("sgd")
def _sgd(params, cfg: Mapping) -> torch.optim.Optimizer:
    return torch.optim.SGD(params, lr=float(cfg["lr"]), momentum=0.9, weight_decay=float(cfg.get("weight_decay", 0.0)))


@SCHEDULES.register("none")
def _constant(opt, epochs: int) -> None:
    return None


@SCHEDULES.register("cosine")
def _cosine(opt, epochs: int):
    """Cosine decay to 0 over the epochs: keeps late epochs from blowing up the spike activity
    that a constant, high lr tends to cause."""
    return torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(epochs, 1))


def make_optimizer(params, cfg: Mapping) -> torch.optim.Optimizer:
    """The optimizer ``train.optimizer`` names, over ``params``."""
    return OPTIMIZERS.get(str(cfg["optimizer"]))(params, cfg)


def make_schedule(opt, name: str | None, epochs: int):
    """The per-epoch learning-rate schedule ``train.schedule`` names (None for ``none``)."""
    return SCHEDULES.get("none" if name is None else str(name))(opt, epochs)


def make_loss(cfg: Mapping) -> SpikeRate:
    """The training loss from the ``train`` config (the one place its rates are read)."""
    return SpikeRate(float(cfg["loss"]["true_rate"]), float(cfg["loss"]["false_rate"]))


def _to(batch, device):
    *inputs, label = batch
    return [x.to(device, non_blocking=True) for x in inputs], label.to(device)


@torch.no_grad()
def evaluate(model, loader: DataLoader, loss_fn, device) -> dict:
    """Mean loss per sample, accuracy, and the labels and predictions of every sample."""
    model.eval()
    total, n, y_true, y_pred = 0.0, 0, [], []
    for batch in loader:
        inputs, label = _to(batch, device)
        out = model(*inputs)
        total += float(loss_fn(out, label))
        n += len(label)
        y_true.append(label.cpu())
        y_pred.append(predict(out).cpu())
    y_true, y_pred = torch.cat(y_true).numpy(), torch.cat(y_pred).numpy()
    return {"loss": total / max(n, 1), "accuracy": float((y_true == y_pred).mean()), "y_true": y_true,
            "y_pred": y_pred}


class History(list):
    """The per-epoch metrics; ``last`` holds the final epoch's full evaluations by split name
    ("val", "test"), labels and predictions included, so the caller need not evaluate again."""

    last: dict

    def __init__(self) -> None:
        super().__init__()
        self.last = {}


def fit(
    model: torch.nn.Module,
    train_loader: DataLoader,
    test_loader: DataLoader | None,
    cfg: Mapping,
    device: torch.device,
    on_epoch: Callable[[int, dict], None] | None = None,
    progress: bool = True,
    val_loader: DataLoader | None = None,
) -> History:
    """Train for cfg.epochs; after each epoch call ``on_epoch(epoch, metrics)``.

    Every epoch is scored on the validation split (``val/*``, what studies select and prune on)
    and on the test split (``test/*``, kept for the record and its curve, never for choices);
    a missing or empty ``test_loader`` (a release without its test half) scores only validation.
    ``on_epoch`` may raise to stop early (a pruner does); the history so far is kept by the caller.
    """
    from snnstudy.progress import bar as progress_bar

    loss_fn = make_loss(cfg)
    opt = make_optimizer([p for p in model.parameters() if p.requires_grad], cfg)
    history = History()
    epochs = int(cfg["epochs"])
    sched = make_schedule(opt, cfg.get("schedule", "none"), epochs)
    clip = cfg.get("grad_clip")
    bar = progress_bar(range(1, epochs + 1), desc="epochs", unit="epoch", disable=not progress)
    for epoch in bar:
        model.train()
        total, correct, n = 0.0, 0, 0
        inner = progress_bar(train_loader, desc=f"epoch {epoch}/{epochs}", unit="batch", leave=False,
                             disable=not progress)
        for b, batch in enumerate(inner):
            inputs, label = _to(batch, device)
            out = model(*inputs)
            loss = loss_fn(out, label)
            value = loss.item()
            if not math.isfinite(value):
                raise NonFiniteLossError(
                    f"train loss is {value} at epoch {epoch}, batch {b} "
                    f"(train.lr={cfg['lr']} may be too high)"
                )
            opt.zero_grad(set_to_none=True)
            loss.backward()
            if clip:
                torch.nn.utils.clip_grad_norm_(model.parameters(), float(clip))
            opt.step()
            total += value
            n += len(label)
            correct += int((predict(out) == label).sum())
            inner.set_postfix(loss=f"{total / n:.4f}")
        if sched is not None:
            sched.step()
        metrics = {TRAIN_LOSS: total / max(n, 1), TRAIN_ACCURACY: correct / max(n, 1)}
        history.last = {}
        if val_loader is not None:
            val = history.last["val"] = evaluate(model, val_loader, loss_fn, device)
            metrics.update({VAL_LOSS: val["loss"], VAL_ACCURACY: val["accuracy"]})
        every = cfg.get("test_every", 1)
        if test_loader is not None and len(test_loader.dataset) and (epoch == epochs or (every and epoch % every == 0)):
            test = history.last["test"] = evaluate(model, test_loader, loss_fn, device)
            metrics.update({TEST_LOSS: test["loss"], TEST_ACCURACY: test["accuracy"]})
        history.append({"epoch": epoch, **metrics})
        shown = VAL_ACCURACY if val_loader is not None else TEST_ACCURACY
        scores = {shown.replace("/accuracy", "_acc"): f"{metrics[shown]:.3f}"} if shown in metrics else {}
        bar.set_postfix(loss=f"{metrics[TRAIN_LOSS]:.4f}", **scores)
        if on_epoch is not None:
            on_epoch(epoch, metrics)
    return history


@torch.inference_mode()
def measure_latency(model, dataset, n_samples: int, device: torch.device, warmup: int = 2) -> np.ndarray:
    """Wall time (ms) to run ``model`` on each of the first ``n_samples`` test samples at batch 1,
    after ``warmup`` untimed runs (first-call allocations, caches, lazy kernel loads).

    ``model`` is a torch module or any callable on the batched inputs (the event engine).
    """
    if hasattr(model, "eval"):
        model.eval()
    n = min(n_samples, len(dataset))
    times = []
    for i in [0] * warmup + list(range(n)):
        *inputs, _ = dataset[i]
        inputs = [torch.as_tensor(x)[None].to(device) for x in inputs]
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        t0 = time.perf_counter()
        model(*inputs)
        if device.type == "cuda":
            torch.cuda.synchronize(device)
        times.append((time.perf_counter() - t0) * 1000.0)
    return np.asarray(times[warmup:])
