"""The paper's recipe as one command: event arm, then depth arm, then the fusion arm initialised
from both, repeated per seed, recorded as linked MLflow runs under one pipeline parent run.

The parent run is found again by the pipeline's name and a fingerprint of its config, so the same
command resumes an interrupted pipeline at the first arm that has no finished run, and adding
seeds only trains the new ones. Another config under the same name starts a new parent run.
"""

from __future__ import annotations

import json
import logging
import math
from collections.abc import Mapping
from pathlib import Path

from omegaconf import DictConfig, OmegaConf

from snnstudy import tracking
from snnstudy.arms import ARMS
from snnstudy.arms import arm as arm_kind
from snnstudy.compose import command_overrides, compose
from snnstudy.compose import fingerprint as compose_fingerprint
from snnstudy.errors import ConfigError
from snnstudy.records import (
    ARM_TAG,
    COMMAND_TAG,
    ERROR_TAG,
    FINGERPRINT_TAG,
    KIND_TAG,
    LATENCY_EVENT_MS,
    LATENCY_SAMPLE_MS,
    PIPELINE_TAG,
    SEED_TAG,
    TEST_ACCURACY,
    TRAIN_ACCURACY,
    VAL_ACCURACY,
    default_tracking_uri,
)

log = logging.getLogger(__name__)

#: Keys that do not change what a pipeline computes (where it is recorded, how many seeds).
_NOT_FINGERPRINTED = ("tracking", "cache_dir", "pipeline.seeds", "train.device", "train.num_threads", "arm",
                      "train.epochs", "train.seed")


def fingerprint(cfg: DictConfig) -> str:
    return compose_fingerprint(cfg, _NOT_FINGERPRINTED)


def _check(p: Mapping) -> list[str]:
    names = [str(a) for a in p["arms"]]
    if not names:
        raise ConfigError("pipeline.arms", names, f"name one or more of {list(ARMS)}")
    for i, name in enumerate(names):
        missing = [n for n in arm_kind(name).needs if n not in names[:i]]  # an unknown arm: a ConfigError
        if missing:
            raise ConfigError("pipeline.arms", names, f"{name} starts from the {' and '.join(missing)} arm(s), "
                                                      f"so they must come before it")
    for a in names:
        if a not in p["epochs"] or int(p["epochs"][a]) < 1:
            raise ConfigError(f"pipeline.epochs.{a}", p["epochs"].get(a), "give a number of epochs >= 1")
    seeds = list(p["seeds"])
    if not seeds or len(set(seeds)) != len(seeds):
        raise ConfigError("pipeline.seeds", seeds, "give distinct seeds")
    return names


def find_parent(c, experiment_id: str, name: str, fp: str | None = None):
    """The newest pipeline parent run of this name (and fingerprint), or None."""
    flt = f"tags.`{KIND_TAG}` = 'pipeline' and tags.`{PIPELINE_TAG}` = '{name}'"
    if fp:
        flt += f" and tags.`{FINGERPRINT_TAG}` = '{fp}'"
    runs = c.search_runs([experiment_id], flt, order_by=["attributes.start_time DESC"], max_results=1)
    return runs[0] if runs else None


def arm_runs(c, experiment_id: str, parent_id: str) -> dict[tuple[int, str], object]:
    """Finished arm runs of one pipeline, by (seed, arm); the newest wins."""
    done = {}
    for r in tracking.child_runs(c, [experiment_id], parent_id):
        done[(int(r.data.tags[SEED_TAG]), r.data.tags[ARM_TAG])] = r
    return done


def run_pipeline(cfg: DictConfig) -> dict:
    """`python -m snnstudy +experiment=paper`: train the arms in order per seed; summarise."""
    from hydra.core.hydra_config import HydraConfig

    from snnstudy.job import arm_data, run

    p = OmegaConf.to_container(cfg.pipeline, resolve=True)
    arms = _check(p)
    name, seeds = str(p["name"]), [int(s) for s in p["seeds"]]
    for arm in arms:  # a missing download is named before hours of training
        arm_data(cfg.data, arm)
    fp = fingerprint(cfg)
    tr = OmegaConf.to_container(cfg.tracking, resolve=True)
    c = tracking.client(tr["uri"])
    exp = tracking.experiment_id(c, tr["experiment"], tr.get("artifact_root"))
    parent = find_parent(c, exp, name, fp)
    if parent is None:
        tags = {KIND_TAG: "pipeline", PIPELINE_TAG: name, FINGERPRINT_TAG: fp, **tracking.provenance()}
        parent_id = c.create_run(exp, run_name=name, tags=tags).info.run_id
        tracking.log_params(c, parent_id, tracking.flatten(OmegaConf.to_container(cfg, resolve=True)))
        log.info("pipeline %s: new parent run %s", name, parent_id)
    else:
        parent_id = parent.info.run_id
        c.update_run(parent_id, status="RUNNING")
        # the latest command reproduces every run when it covers every seed run so far (a resume
        # may add seeds); a resume of fewer seeds keeps the command that made them all
        if {seed for seed, _ in arm_runs(c, exp, parent_id)} <= set(seeds):
            c.set_tag(parent_id, COMMAND_TAG, tracking.provenance()[COMMAND_TAG])
        log.info("pipeline %s: resuming parent run %s", name, parent_id)

    base = command_overrides(
        {"tracking.uri": tr["uri"], "tracking.artifact_root": tr.get("artifact_root"),
         "tracking.experiment": tr["experiment"], "cache_dir": cfg.cache_dir},
        drop=("arm", "train.epochs", "train.seed", "arm.init.event", "arm.init.depth", "arm.init.source",
              "pipeline.seeds"),
    )
    out_root = Path(HydraConfig.get().runtime.output_dir)
    try:
        for seed in seeds:
            for arm in arms:
                done = arm_runs(c, exp, parent_id)
                if (seed, arm) in done:
                    log.info("pipeline %s: seed %d %s arm already finished (run %s)", name, seed, arm,
                             done[(seed, arm)].info.run_id)
                    continue
                overrides = [*base, f"arm={arm}", f"train.epochs={int(p['epochs'][arm])}", f"train.seed={seed}",
                             *arm_kind(arm).pipeline_overrides({n: done[(seed, n)].info.run_id
                                                                for n in arm_kind(arm).needs})]
                log.info("pipeline %s: seed %d, %s arm, %s epochs", name, seed, arm, p["epochs"][arm])
                run(compose(overrides), output_dir=out_root / f"seed{seed}-{arm}", parent_run_id=parent_id,
                    extra_tags={PIPELINE_TAG: name, SEED_TAG: str(seed)}, run_name=f"{name}-{arm}-seed{seed}")
    except BaseException as exc:
        c.set_tag(parent_id, ERROR_TAG, tracking.redact(f"{type(exc).__name__}: {exc}")[:5000])
        c.set_terminated(parent_id, "KILLED" if isinstance(exc, KeyboardInterrupt) else "FAILED")
        raise
    summary = summarise(c, exp, parent_id, arms, seeds)
    c.set_terminated(parent_id, "FINISHED")
    print(format_summary(name, summary))
    print("\n".join(tracking.summary_lines(
        f"pipeline {name} done ({len(seeds)} seed(s) x {', '.join(arms)})",
        [f"report:  {_report_command(name, tr['uri'])}   (REPORT.md and figures, from these records)"],
        out_root, parent_id, tr["uri"], exp)), flush=True)
    return summary


def _report_command(name: str, uri: str) -> str:
    """The report's command line; it names the records unless they are where it looks first."""
    import shlex

    cmd = f"python -m snnstudy.report {shlex.quote(name)}"
    if uri != default_tracking_uri():
        cmd += f" --tracking-uri {shlex.quote(tracking.redact(uri))}"
    return cmd


def summarise(c, experiment_id: str, parent_id: str, arms, seeds) -> dict:
    """Mean and std over seeds of each arm's final metrics, logged to the parent run."""
    done = arm_runs(c, experiment_id, parent_id)
    summary = {}
    metrics = {}
    for arm in arms:
        runs = [done[(s, arm)] for s in seeds if (s, arm) in done]
        stats = {}
        for key in (TRAIN_ACCURACY, VAL_ACCURACY, TEST_ACCURACY, LATENCY_SAMPLE_MS, LATENCY_EVENT_MS):
            vals = [r.data.metrics[key] for r in runs if key in r.data.metrics]
            if vals:
                mean = sum(vals) / len(vals)
                std = math.sqrt(sum((v - mean) ** 2 for v in vals) / (len(vals) - 1)) if len(vals) > 1 else 0.0
                stats[key] = {"mean": mean, "std": std, "n": len(vals)}
                metrics[f"{arm}/{key.replace('/', '_')}_mean"] = mean
                metrics[f"{arm}/{key.replace('/', '_')}_std"] = std
        summary[arm] = {"runs": [r.info.run_id for r in runs], **stats}
    for k, v in metrics.items():
        c.log_metric(parent_id, k, v)
    c.log_text(parent_id, json.dumps(summary, indent=2), "summary.json")
    return summary


def format_summary(name: str, summary: Mapping) -> str:
    lines = [f"\npipeline {name}: mean +- std over seeds",
             f"{'arm':<8} {'runs':>4} {'train acc':>16} {'val acc':>16} {'test acc':>16} {'ms/sample dense':>16} "
             f"{'ms/sample event':>16}"]

    def cell(stats, key, scale=100.0, unit="%"):
        if key not in stats:
            return "-"
        return f"{scale * stats[key]['mean']:.1f} +- {scale * stats[key]['std']:.1f}{unit}"

    for arm, s in summary.items():
        lines.append(f"{arm:<8} {len(s['runs']):>4} {cell(s, TRAIN_ACCURACY):>16} {cell(s, VAL_ACCURACY):>16} "
                     f"{cell(s, TEST_ACCURACY):>16} "
                     f"{cell(s, LATENCY_SAMPLE_MS, 1.0, ''):>16} {cell(s, LATENCY_EVENT_MS, 1.0, ''):>16}")
    return "\n".join(lines)
