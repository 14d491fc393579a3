"""``python -m snnstudy.bench``: time the paper's SCNN on this machine against a plain-PyTorch
reference of the same network, measured in the same run.

Each (case, implementation) runs in a fresh subprocess, so ``peak_rss_mib`` is that case's own
peak (``ru_maxrss``), not the largest case so far. Prints one JSON line per case::

    {"case": "train", "mode": "float", "batch": 8, "T": 500, "ms_per_sample": ...,
     "ref_ms_per_sample": ..., "ratio": ..., "peak_rss_mib": ..., "ref_peak_rss_mib": ...,
     "device": "cpu", ...}

The reference is what a careful plain-PyTorch user writes: synapses applied to all time steps at
once (time folded into the batch), the CUBA neuron a per-step loop under autograd. Ratios
(ours / reference) are the figures to trust on a noisy shared machine; both sides are medians of
``--repeats`` runs after ``--warmup`` runs, and the processes of one case take their timed runs in
turn (``snnstudy.model.lockstep``), so both sides of a ratio see the same slow spells.

Modes: ``float`` and ``exact`` are the dense paths; ``event`` (inference only, CPU) is the
event-driven engine ``snnstudy.model.event.EventSCNN``, which runs exact-mode numerics, on the
dense input tensor; ``event_list`` (batch 1) the same engine given the sample as a camera
delivers it, a time-sorted list of (x, y, t_us, p) events at the same density (1 ms steps),
binned on the fly. Event lines give ``synops`` (effective synaptic operations per sample, as
NeuroBench counts them: ``snnstudy.model.synops``) and ``ns_per_synop``. Every line names the
kernels' vector level (``isa``, ``--isa``) and the CPU.

Inputs are Bernoulli spike trains of ``--density`` events per pixel and step (DVS gestures at 1 ms
bins are ~1-2 %); the layer spike rates are printed so silent-network artefacts are visible. A
case may name its input shape (``train:8:500:2x120x160`` is the depth arm's 160 x 120 frames).

``--study`` measures what users wait for instead: trained epochs per hour of a small real study
(the default ``depth_encoding`` sweep on ``+debug=smoke`` data) with 1 and 2 worker processes,
and the torch threads each trial ran with (a study gives each worker cores // workers).
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import statistics
import subprocess
import sys
import time
from collections import OrderedDict

import torch
import torch.nn.functional as F

from snnstudy import cbuild
from snnstudy.model import lockstep

PAPER_TOPOLOGY = {
    "input_pool": 4,
    "conv1": {"channels": 16, "kernel": 5},
    "pool1": 2,
    "conv2": {"channels": 32, "kernel": 3},
    "pool2": 2,
    "dense": 512,
    "weight_scale": 4.0,
}
IN_SHAPE = (2, 128, 128)
#: the depth arm's input: 160 x 120 TTFS frames, 2 polarity channels (frame_difference; 1 with none)
DEPTH_SHAPE = (2, 120, 160)
N_CLASSES = 11
#: (case, batch, T[, CxHxW]) of the issue; modes are run for each where they apply.
DEFAULT_CASES = ["train:8:100", "train:8:500", "infer:8:500", "infer:1:2000",
                 "train:8:500:" + "x".join(str(v) for v in DEPTH_SHAPE)]
TRAIN_MODES = ("float", "exact")
INFER_MODES = ("float", "exact", "event", "event_list")
#: the event-list case's time step: T steps of 1 ms (T=2000: a 2 s sample)
EVENT_LIST_DT_US = 1000


# ---------------------------------------------------------------------------------------------
# Plain-PyTorch reference (float semantics, per-step autograd neuron)


class _RefSpike(torch.autograd.Function):
    @staticmethod
    def forward(ctx, v, theta, tau, scale):
        ctx.save_for_backward(v)
        ctx.consts = (theta, tau, scale)
        return (v >= theta).to(v.dtype)

    @staticmethod
    def backward(ctx, g):
        (v,) = ctx.saved_tensors
        theta, tau, scale = ctx.consts
        return g * (scale / (2 * tau)) * torch.exp(-(v - theta).abs() / tau), None, None, None


def _ref_neuron(z, p, norm: bool, training: bool):
    """Per-step CUBA LIF under autograd; z (N, T, ...) time-major; returns delayed spikes."""
    theta, tau, scale = p.spike_threshold, p.surrogate_tau, p.surrogate_scale
    a_c, a_v = 1 - p.current_decay, 1 - p.voltage_decay
    steps = z.shape[1]
    # unbind, not z[:, t]: each indexing op's backward would materialise a full-size zero
    # tensor (O(T^2) memory traffic); unbind's backward stacks the step gradients once.
    if a_c != 0:
        cur, u = [], torch.zeros_like(z[:, 0])
        for zt in z.unbind(1):
            u = a_c * u + zt
            cur.append(u)
        z = torch.stack(cur, 1)
    if norm and training:
        z = z - z.mean(dim=[0, 1, *range(3, z.dim())], keepdim=True)
    v_state = torch.zeros_like(z[:, 0])
    spikes = [torch.zeros_like(v_state)]  # 1-step output delay
    for zt in z.unbind(1)[: steps - 1]:
        v = a_v * v_state + zt
        s = _RefSpike.apply(v, theta, tau, scale)
        v_state = v - (v * s).detach()
        spikes.append(s)
    return torch.stack(spikes, 1)


class ReferenceSCNN(torch.nn.Module):
    """The paper network in plain PyTorch; input (N, T, C, H, W) float (time-major)."""

    def __init__(self, ours) -> None:
        super().__init__()
        self.p = ours.params
        self.pools = {}
        self.weights = torch.nn.ParameterDict()
        self.norm = ours.head.dense1.neuron.norm
        self.layers = []
        for name, block in [*ours.features.named_children(), *ours.head.named_children()]:
            kind = type(block).__name__
            if kind == "Pool":
                self.layers.append(("pool", name, block.kernel))
            elif kind == "Conv":
                self.weights[name] = torch.nn.Parameter(block.weight.detach().clone())
                self.layers.append(("conv", name, block.padding))
            elif kind == "Dense":
                self.weights[name] = torch.nn.Parameter(block.weight.detach().clone())
                self.layers.append(("dense", name, None))
            elif kind == "Flatten":
                self.layers.append(("flatten", name, None))

    def forward(self, x):
        n, steps = x.shape[:2]
        for kind, name, arg in self.layers:
            if kind == "flatten":
                x = x.reshape(n, steps, -1)
                continue
            if kind == "dense":
                z = F.linear(x, self.weights[name])
                norm = self.norm
            else:
                frames = x.reshape(n * steps, *x.shape[2:])
                if kind == "pool":
                    y = F.avg_pool2d(frames, arg, stride=arg) * (arg * arg)
                    norm = False
                else:
                    y = F.conv2d(frames, self.weights[name], padding=arg)
                    norm = self.norm
                z = y.reshape(n, steps, *y.shape[1:])
            x = _ref_neuron(z, self.p, norm, self.training)
        return x.transpose(1, 2)


# ---------------------------------------------------------------------------------------------


def _spikes(batch: int, steps: int, density: float, seed: int = 0, shape=IN_SHAPE) -> torch.Tensor:
    """One sample at a time: the float draws of a whole batch (0.5 GB at b8 T=500) would set the
    peak RSS that the benchmark is meant to report for the network."""
    gen = torch.Generator().manual_seed(seed)
    x = torch.empty(batch, *shape, steps, dtype=torch.uint8)
    for i in range(batch):
        x[i] = torch.rand(*shape, steps, generator=gen) < density
    return x


def _event_list(batch: int, steps: int, density: float, seed: int = 0, shape=IN_SHAPE):
    """The events of one sample at the dense case's density, as a camera delivers them: (x, y,
    t_us, p) records sorted by time, uniform over the sensor and the sample."""
    import numpy as np

    from snnstudy.data.types import EVENT_DTYPE

    c, h, w = shape
    rng = np.random.default_rng(seed)
    n = int(round(c * h * w * steps * density))
    ev = np.empty(n, EVENT_DTYPE)
    ev["x"], ev["y"], ev["p"] = rng.integers(0, w, n), rng.integers(0, h, n), rng.integers(0, 2, n)
    ev["t"] = np.sort(rng.integers(0, steps * EVENT_LIST_DT_US, n))
    return ev


def _build(mode: str, device: str, shape=IN_SHAPE):
    from snnstudy.model import SCNN, CubaParams

    torch.manual_seed(0)
    params = CubaParams(mode="float" if mode == "float" else "exact")  # event runs exact numerics
    return SCNN(tuple(shape), N_CLASSES, PAPER_TOPOLOGY, params, dropout=0.1, norm=True).to(device)


def _timed(fn, warmup: int, repeats: int, device: str) -> list[float]:
    times = []
    for i in range(warmup + repeats):
        if device.startswith("cuda"):
            torch.cuda.synchronize(device)  # the device measured, not the current one
        t0 = time.perf_counter()
        fn()
        if device.startswith("cuda"):
            torch.cuda.synchronize(device)
        if i >= warmup:
            times.append(time.perf_counter() - t0)
    return times


def _layer_rates(net, x) -> dict:
    """Mean spike rate of each block's output (eval mode) -- to show the network is not silent.
    The blocks run one by one (the forward fuses a block with the sum pool after it, which
    would hide that block's own spikes)."""
    from snnstudy.model.blocks import Pool

    rates = {}
    blocks = [*net.features.named_children(), *net.head.named_children()]
    with torch.no_grad():
        net.eval()
        out = x
        for i, (name, mod) in enumerate(blocks):
            if i == 0 and isinstance(mod, Pool):
                out = mod.activate(mod.synapse_raw(x, torch.float32))
            else:
                out = mod(out)
            if hasattr(mod, "neuron"):
                rates[name] = round(out.float().mean().item(), 4)
    return rates


def _prepare(spec: dict):
    """(one timed iteration, times -> the JSON record) of the measurement ``spec``."""
    torch.set_num_threads(spec["threads"]) if spec.get("threads") else None
    device, case, impl = spec["device"], spec["case"], spec["impl"]
    batch, steps = spec["batch"], spec["T"]
    mode = spec["mode"]
    shape = tuple(spec.get("in_shape") or IN_SHAPE)
    x_cpu = _spikes(batch, steps, spec["density"], shape=shape)
    net = _build("event" if mode == "event_list" else mode, device, shape)
    record = {}
    if impl == "ref":
        from snnstudy.model.blocks import to_time_major

        model = ReferenceSCNN(net).to(device)
        x = to_time_major(x_cpu.to(device), torch.float32).permute(0, 4, 1, 2, 3)  # (N, T, C, H, W) view
    else:
        model = net
        x = x_cpu.to(device)
    label = torch.arange(batch, device=device) % N_CLASSES
    events = None
    if case == "train":
        from snnstudy.model import SpikeRate

        loss_fn = SpikeRate()
        opt = torch.optim.Adam(model.parameters(), lr=1e-3)
        model.train()

        def step():
            out = model(x)
            loss = loss_fn(out, label)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
    else:
        model.eval()
        if impl == "ours" and mode in ("event", "event_list"):
            from snnstudy.model.event import EventSCNN

            engine = EventSCNN(net)
            if mode == "event_list":
                events = _event_list(batch, steps, spec["density"], shape=shape)
                record["events"] = int(events.size)

                def step():
                    engine.run_events(events, steps, EVENT_LIST_DT_US)
            else:
                def step():
                    engine(x)
        else:
            def step():
                with torch.no_grad():
                    model(x)
    return step, lambda times: _finish(spec, record, times, net, x, events)


def _finish(spec: dict, record: dict, times: list[float], net, x, events) -> dict:
    device, batch, steps, mode, impl = spec["device"], spec["batch"], spec["T"], spec["mode"], spec["impl"]
    shape = tuple(spec.get("in_shape") or IN_SHAPE)
    record["ms_per_sample"] = 1000 * statistics.median(times) / batch
    record["runs_ms_per_sample"] = [round(1000 * t / batch, 2) for t in times]
    record["peak_rss_mib"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    if impl == "ours":
        from snnstudy.model import native

        record["isa"] = native.isa()
    if impl == "ours" and spec.get("rates"):
        record["layer_rates"] = _layer_rates(_build(mode, device, shape), x)
    if impl == "ours" and mode in ("event", "event_list"):
        from snnstudy.model import synops

        if mode == "event_list":  # the operations of the list's own events (binned as the engine bins them)
            from snnstudy.encoding import events_to_spikes

            c, h, w = shape
            x = torch.from_numpy(events_to_spikes(events, (w, h), (w, h), EVENT_LIST_DT_US / 1000,
                                                  steps * EVENT_LIST_DT_US / 1000)).to(torch.uint8)[None]
        ops = synops.count(net, x)
        record["synops"] = round(ops.total)
        record["ns_per_synop"] = round(1e6 * record["ms_per_sample"] / ops.total, 3) if ops.total else None
        record["layer_synops"] = {k: round(v) for k, v in ops.layers.items()}
        record["layer_rates"] = {k: round(v, 4) for k, v in ops.rates.items()}
    return record


def _parse_case(text: str) -> tuple[str, int, int, tuple[int, int, int]]:
    try:
        case, batch, steps, *rest = text.split(":")
        if case not in ("train", "infer") or len(rest) > 1:
            raise ValueError
        shape = tuple(int(v) for v in rest[0].split("x")) if rest else IN_SHAPE
        if len(shape) != 3 or min(shape) < 1 or int(batch) < 1 or int(steps) < 1:
            raise ValueError
        return case, int(batch), int(steps), shape
    except ValueError:
        raise SystemExit(f"--cases: {text!r} is not train|infer:BATCH:T[:CxHxW]") from None


def study_throughput(workers: int, trials: int, epochs: int, timeout_s: float) -> dict:
    """Trained epochs per hour of a small real study (the default depth_encoding sweep on the
    +debug=smoke data, no pruning, no confirmation) with ``workers`` worker processes, run in a
    fresh directory; with the torch threads each trial recorded (cores // workers expected)."""
    import sqlite3
    import tempfile
    from pathlib import Path

    import optuna

    from snnstudy.records import DUPLICATE_ATTR, LATENCY_THREADS_TAG

    repo = str(Path(__file__).resolve().parents[2])
    path = os.pathsep.join(p for p in (repo, os.environ.get("PYTHONPATH")) if p)
    cmd = [sys.executable, "-m", "snnstudy", "+sweep=depth_encoding", "+debug=smoke", f"sweep.n_workers={workers}",
           f"sweep.n_trials={trials}", "sweep.pruner=none", "sweep.confirm_seeds=0", "sweep.timeout_s=null",
           f"train.epochs={epochs}"]
    with tempfile.TemporaryDirectory(prefix="snnstudy-bench-study-") as tmp:
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, cwd=tmp, env={**os.environ, "PYTHONPATH": path}, capture_output=True, text=True,
                              timeout=timeout_s)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            raise RuntimeError(f"study with {workers} worker(s) failed:\n{(proc.stderr or proc.stdout)[-4000:]}")
        storage = f"sqlite:///{tmp}/optuna.db"
        optuna.logging.set_verbosity(optuna.logging.WARNING)
        (summary,) = optuna.get_all_study_summaries(storage)
        study = optuna.load_study(study_name=summary.study_name, storage=storage)
        trained = [t for t in study.trials if t.state == optuna.trial.TrialState.COMPLETE
                   and DUPLICATE_ATTR not in t.user_attrs]
        n_epochs = sum(len(t.intermediate_values) for t in trained)
        trial_s = sorted((t.datetime_complete - t.datetime_start).total_seconds() for t in trained)
        with sqlite3.connect(f"{tmp}/mlflow.db") as db:
            threads = sorted({int(v) for (v,) in db.execute("SELECT value FROM tags WHERE key = ?",
                                                           (LATENCY_THREADS_TAG,))})
    return OrderedDict(case="study", sweep="depth_encoding +debug=smoke", workers=workers, trials=len(trained),
                       epochs=n_epochs, wall_s=round(wall, 1), epochs_per_hour=round(3600 * n_epochs / wall, 1),
                       trial_s_median=round(trial_s[len(trial_s) // 2], 1) if trial_s else None,
                       torch_threads_per_trial=threads, cpu_count=os.cpu_count())


def _levels(text: str | None) -> list[str]:
    """The vector levels to time: those named (each checked against this CPU), or the one loaded."""
    have = cbuild.cpu_isa_levels()
    if text is None:
        try:
            return [cbuild.isa_level()]
        except cbuild.IsaError as e:
            raise SystemExit(str(e)) from None
    names = have if text.strip() == "all" else [v.strip() for v in text.split(",") if v.strip()]
    for name in names:
        if name not in cbuild.ISA_LEVELS:
            raise SystemExit(f"--isa: unknown level {name!r} (choose from {', '.join(cbuild.ISA_LEVELS)} or all)")
        if name not in have:
            raise SystemExit(f"--isa: this CPU ({cbuild.cpu_model()}) cannot run {name}; it runs {', '.join(have)}")
    return names


def _case_lines(args, text: str, modes, levels: list[str], cpu: str) -> list[dict]:
    """The printed lines of one ``--cases`` entry: its measurements timed in turn (with the
    reference first, unless ``--no-ref``), then one line per mode and level."""
    case, batch, steps, shape = _parse_case(text)
    lines = []
    base = {"device": args.device, "case": case, "batch": batch, "T": steps, "density": args.density,
            "warmup": args.warmup, "repeats": args.repeats, "threads": args.threads, "in_shape": list(shape)}
    runs = []
    for mode, level in ((m, lv) for m in (TRAIN_MODES if case == "train" else INFER_MODES) for lv in levels):
        if modes is not None and mode not in modes:
            continue
        if mode.startswith("event") and args.device != "cpu":
            continue  # the event-driven engine is a CPU path
        if mode == "event_list" and batch != 1:
            continue  # an event list is one sample
        runs.append(({**base, "impl": "ours", "mode": mode, "rates": mode != "event"}, level))
    if not runs:  # the reference alone would be timed for nothing
        print(f"# {text}: none of the modes asked for applies here", file=sys.stderr, flush=True)
        return []
    if not args.no_ref:
        runs.insert(0, ({**base, "impl": "ref", "mode": "float"}, None))
    records = lockstep.run([(["-m", "snnstudy.model.bench", "--lockstep", json.dumps(spec)],
                             {cbuild.ISA_ENV: level} if level else {}, spec) for spec, level in runs], args.repeats)
    ref = None if args.no_ref else records.pop(0)
    for (spec, _), ours in zip(runs[0 if args.no_ref else 1:], records, strict=True):
        mode = spec["mode"]
        line = OrderedDict(case=case, mode=mode, isa=ours["isa"], batch=batch, T=steps, in_shape=list(shape),
                           ms_per_sample=round(ours["ms_per_sample"], 2),
                           ref_ms_per_sample=None if ref is None else round(ref["ms_per_sample"], 2),
                           ratio=None if ref is None else round(ours["ms_per_sample"] / ref["ms_per_sample"], 4),
                           peak_rss_mib=round(ours["peak_rss_mib"], 1),
                           ref_peak_rss_mib=None if ref is None else round(ref["peak_rss_mib"], 1),
                           device=args.device, density=args.density, repeats=args.repeats,
                           runs_ms_per_sample=ours["runs_ms_per_sample"],
                           ref_runs_ms_per_sample=None if ref is None else ref["runs_ms_per_sample"],
                           threads=torch.get_num_threads() if not args.threads else args.threads, cpu=cpu)
        for key in ("events", "synops", "ns_per_synop", "layer_synops", "layer_rates"):
            if key in ours:
                line[key] = ours[key]
        lines.append(line)
    return lines


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m snnstudy.bench", description=__doc__.split("\n\n")[0])
    ap.add_argument("--device", default="cpu", help="cpu or cuda[:i]")
    ap.add_argument("--cases", default=",".join(DEFAULT_CASES),
                    help="comma list of train|infer:BATCH:T[:CxHxW] (input shape; default 2x128x128)")
    ap.add_argument("--modes", default=None, help="comma list of float,exact,event (default: all that apply)")
    # 5: on a shared 2-core machine one run in three or four can take 1.5x (seen on AMD EPYC),
    # which moves a median of 3 but not of 5
    ap.add_argument("--repeats", type=int, default=5, help="timed runs per case (median reported)")
    ap.add_argument("--warmup", type=int, default=1)
    ap.add_argument("--density", type=float, default=0.02, help="input events per pixel per step")
    ap.add_argument("--no-ref", action="store_true", help="skip the plain-PyTorch reference")
    ap.add_argument("--threads", type=int, default=0, help="torch threads (0: torch's default)")
    ap.add_argument("--isa", default=None,
                    help="comma list of kernel vector levels to run (baseline,avx2,avx512), or 'all' that "
                         "this CPU has (default: the best one, or $SNNSTUDY_ISA)")
    ap.add_argument("--study", action="store_true",
                    help="instead: study throughput (trained epochs per hour) for --study-workers")
    ap.add_argument("--study-workers", default="1,2", help="comma list of worker counts for --study")
    ap.add_argument("--study-trials", type=int, default=4, help="trials per --study run")
    ap.add_argument("--study-epochs", type=int, default=2, help="epochs per trial in --study")
    ap.add_argument("--lockstep", help=argparse.SUPPRESS)
    args = ap.parse_args(argv)
    if args.lockstep:
        spec = json.loads(args.lockstep)
        step, finish = _prepare(spec)
        lockstep.serve(lambda n: _timed(step, 0, n, spec["device"]), int(spec["warmup"]), finish)
        return 0
    if args.study:
        try:
            counts = [int(v) for v in args.study_workers.split(",")]
        except ValueError:
            raise SystemExit(f"--study-workers: {args.study_workers!r} is not a comma list of integers") from None
        if min(counts) < 1 or args.study_trials < 1 or args.study_epochs < 1:
            raise SystemExit("--study-workers, --study-trials and --study-epochs must be >= 1")
        for k in counts:
            print(json.dumps(study_throughput(k, args.study_trials, args.study_epochs, timeout_s=3600)), flush=True)
        return 0
    if args.device.startswith("cuda") and not torch.cuda.is_available():
        raise SystemExit("--device cuda: no CUDA device here")
    modes = None if args.modes is None else args.modes.split(",")
    for m in modes or []:
        if m not in INFER_MODES:
            raise SystemExit(f"--modes: unknown mode {m!r} (choose from {INFER_MODES})")
    levels = _levels(args.isa)
    cpu = cbuild.cpu_model()
    print(f"# CPU {cpu}; kernel vector levels it runs: {', '.join(cbuild.cpu_isa_levels())}; "
          f"timing {', '.join(levels)}", file=sys.stderr, flush=True)
    for text in args.cases.split(","):
        for line in _case_lines(args, text, modes, levels, cpu):
            print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
