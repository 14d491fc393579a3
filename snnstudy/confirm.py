"""A study's confirmation and verdict: the best trials and the baseline re-trained like against
like (the same new seeds, the same subject folds), compared recording by recording, and the
config that wins saved as ``best_config.yaml``.

The search picks the top of many noisy trials, so its winner's own figure is optimistic. Only
fresh seeds, run for the baseline as well, tell whether the winner is better: the verdict
(improved / no evidence / worse) comes from the paired differences and their interval
(snnstudy.verdict), and where there is no evidence the baseline stays the recommended config.
"""

from __future__ import annotations

import logging
import multiprocessing as mp
import tempfile
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import optuna
from optuna.trial import TrialState

from snnstudy import tracking, verdict
from snnstudy.compose import compose
from snnstudy.records import (
    BASELINE_ATTR,
    BASELINE_TAG,
    BEST_CONFIG_ARTIFACT,
    CONFIRM_TAG,
    DUPLICATE_ATTR,
    FINGERPRINT_ATTR,
    FOLD_TAG,
    KIND_TAG,
    PREDICTIONS_CSV,
    STUDY_TAG,
    TRIAL_TAG,
    VAL_ACCURACY,
    VERDICT_METHOD_TAG,
    VERDICT_TAG,
    VERDICT_TEXT_TAG,
    confirm_metric,
    verdict_metric,
)
from snnstudy.space import format_value

log = logging.getLogger(__name__)

BASELINE = "baseline"  # the trial tag of the baseline's confirmation runs when no trial is the baseline


def fold_override(fold: Sequence[int] | None, key: str = "data.val_subjects") -> list[str]:
    """The override that holds one fold's subjects out for validation (none: the configured split)."""
    return [] if fold is None else [f"{key}=[{','.join(str(int(s)) for s in fold)}]"]


def _resolved(study: optuna.Study, t):
    by_number = {x.number: x for x in study.get_trials(deepcopy=False)}
    return by_number.get(t.user_attrs.get(DUPLICATE_ATTR), t)


def candidates(study: optuna.Study, top_k: int) -> tuple[list, object | None]:
    """(the ``top_k`` best completed trials that are not the baseline's config, the baseline
    trial or None). For several objectives, the Pareto front ordered by the first objective."""
    trials = study.get_trials(deepcopy=False)
    base = next((t for t in trials if t.user_attrs.get(BASELINE_ATTR)), None)
    base_fp = base.user_attrs.get(FINGERPRINT_ATTR) if base is not None else None
    sign = 1 if study.directions[0] == optuna.study.StudyDirection.MAXIMIZE else -1
    pool = (study.best_trials if len(study.directions) > 1 else
            [t for t in trials if t.state == TrialState.COMPLETE])
    pool = sorted(pool, key=lambda t: (-sign * t.values[0], t.number))
    out, seen = [], set()
    for t in pool:
        t = _resolved(study, t)
        fp = t.user_attrs.get(FINGERPRINT_ATTR)
        if t.user_attrs.get(BASELINE_ATTR) or (fp is not None and fp == base_fp) or t.number in seen or fp in seen:
            continue
        seen |= {t.number, fp}
        out.append(t)
        if len(out) == top_k:
            break
    return out, base


def trial_params(spec, trial) -> list[str]:
    return [f"{key}={format_value(trial.params[key])}" for key in spec.params if key in trial.params]


def _confirm_one(args) -> dict:
    overrides, out, parent, tags, run_name, threads = args
    if threads:
        import torch

        torch.set_num_threads(threads)
    from snnstudy.job import run

    result = run(compose(overrides), output_dir=out, progress=False, parent_run_id=parent, extra_tags=tags,
                 run_name=run_name)
    return {k: v for k, v in result.items() if isinstance(v, int | float | str)} | {
        "history": result.get("history", []), "predictions": result.get("predictions", {})}


def _finished(c, spec) -> dict[tuple[str, int, int], dict]:
    """Confirmation runs that already finished (a resumed study): (trial tag, seed, fold) -> record."""
    exp = tracking.experiment_id(c, spec.tracking["experiment"], spec.tracking.get("artifact_root"))
    done = {}
    for r in tracking.child_runs(c, [exp], spec.parent_run_id, tags={KIND_TAG: "confirm"}):
        tags = r.data.tags
        if CONFIRM_TAG in tags and TRIAL_TAG in tags:
            done[(tags[TRIAL_TAG], int(tags[CONFIRM_TAG]), int(tags.get(FOLD_TAG, 0)))] = {
                "metrics": dict(r.data.metrics), "run_id": r.info.run_id}
    return done


def _outcomes(c, record: dict) -> dict[str, dict[str, bool]]:
    """{split: {recording: correct}} of one confirmation run, from its result or its artifact."""
    if "outcomes" in record:
        return record["outcomes"]
    from snnstudy.job import read_predictions_csv

    with tempfile.TemporaryDirectory() as tmp:
        try:
            text = Path(c.download_artifacts(record["run_id"], PREDICTIONS_CSV, tmp)).read_text()
        except Exception as exc:
            raise tracking.TrackingError(f"run {record['run_id']}: cannot read its {PREDICTIONS_CSV} "
                                         f"({tracking.store_error_text(exc)})") from None
    record["outcomes"] = read_predictions_csv(text)  # read once, for every split
    return record["outcomes"]


def confirm(study: optuna.Study, spec, seeds_n: int, top_k: int, seed0: int, run_many=None) -> dict | None:
    """Re-train the baseline and the ``top_k`` best trials with ``seeds_n`` new seeds on every
    fold (child runs tagged with trial, seed and fold; finished ones of a resumed study are
    reused; ``run_many(fn, args, what)`` runs them elsewhere, as SLURM jobs), decide the verdict
    on validation, and log it, the confirmed figures and the kept config to the parent run."""
    cands, base = candidates(study, top_k)
    c = tracking.client(spec.tracking["uri"])
    folds = spec.folds or [None]
    if not cands:
        text = "the baseline stayed best: no trial other than the default config completed; the baseline is kept"
        _log_verdict(c, spec, verdict.NO_EVIDENCE, text, {})
        _log_best_config(c, spec, [], "the baseline (the default config): " + text)
        return {"verdict": verdict.NO_EVIDENCE, "text": text, "trial": None, "metrics": {}, "run_ids": []}
    if not seeds_n:
        best = cands[0]
        text = "not confirmed (sweep.confirm_seeds=0): no verdict; best_config.yaml is the search's best"
        _log_verdict(c, spec, "unconfirmed", text, {})
        _log_best_config(c, spec, trial_params(spec, best), f"trial {best.number}, the search's best (unconfirmed)")
        return {"verdict": "unconfirmed", "text": text, "trial": best.number, "metrics": {}, "run_ids": []}
    seeds = [seed0 + 1 + i for i in range(seeds_n)]
    base_tag = str(base.number) if base is not None else BASELINE
    configs = [(base_tag, [], True)] + [(str(t.number), trial_params(spec, t), False) for t in cands]
    done = _finished(c, spec)
    jobs, keys = [], []
    for tag, params, is_base in configs:
        for s in seeds:
            for j, fold in enumerate(folds):
                if (tag, s, j) in done:
                    continue
                tags = {STUDY_TAG: spec.study_name, TRIAL_TAG: tag, KIND_TAG: "confirm", CONFIRM_TAG: str(s),
                        FOLD_TAG: str(j)}
                if is_base:
                    tags[BASELINE_TAG] = "true"
                who = "baseline" if is_base else f"#{tag}"
                name = f"{spec.study_name} {who} seed {s}" + (f" fold {j}" if fold is not None else "")
                out = Path(spec.output_dir) / f"confirm-{tag}-seed{s}-fold{j}"
                jobs.append(([*spec.base_overrides, *params, f"train.seed={s}", *fold_override(fold, spec.fold_key)],
                             str(out), spec.parent_run_id, tags, name, None))
                keys.append((tag, s, j))
    if jobs:
        log.info("study %s: confirming the baseline and trial(s) %s with seeds %s on %d fold(s): %d run(s)",
                 spec.study_name, [t.number for t in cands], seeds, len(folds), len(jobs))
    workers = min(len(jobs), int(spec.sweep.get("n_workers", 1)))
    if run_many is not None and jobs:  # SLURM jobs (snnstudy.launch)
        results = run_many(_confirm_one, [(*j[:5], spec.threads) for j in jobs], "confirmation")
    else:
        results = _run_confirmations(spec, jobs, workers)
    for key, res in zip(keys, results, strict=True):
        done[key] = {"metrics": {**{m: v for m, v in res["history"][-1].items() if "/" in m},
                                 **{m: v for m, v in res.items() if "/" in m}},
                     "run_id": res["run_id"],
                     "outcomes": {split: {k: y == p for k, y, p in items}
                                  for split, items in res["predictions"].items()}}
    return _decide(c, spec, study, configs, seeds, folds, done)


def _run_confirmations(spec, jobs: list[tuple], workers: int) -> list[dict]:
    """The confirmation runs, here or in ``workers`` processes, in the order of ``jobs``; a
    progress line (or bar) after each one that ends, with its validation accuracy."""
    from snnstudy.progress import bar

    if not jobs:
        return []
    results: list[dict | None] = [None] * len(jobs)
    progress = bar(desc=f"study {spec.study_name}: confirmation", total=len(jobs), unit="run")

    def done(i: int, res: dict) -> None:
        results[i] = res
        acc = next((h[VAL_ACCURACY] for h in reversed(res.get("history", [])) if VAL_ACCURACY in h), None)
        who = jobs[i][4].removeprefix(f"{spec.study_name} ")  # the bar names the study
        progress.set_postfix(last=who + (f" val/accuracy {acc:.3f}" if acc is not None else ""))
        progress.update()

    with progress:
        if workers > 1:
            from concurrent.futures import ProcessPoolExecutor, as_completed

            with ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn")) as pool:
                futures = {pool.submit(_confirm_one, (*j[:5], spec.threads)): i for i, j in enumerate(jobs)}
                try:
                    for future in as_completed(futures):
                        done(futures[future], future.result())
                except BaseException:  # a failed run: the ones not started yet are not started
                    pool.shutdown(wait=True, cancel_futures=True)
                    raise
        else:
            for i, j in enumerate(jobs):
                done(i, _confirm_one(j))
    return results


def _pooled(c, done, tag, seeds, folds, split) -> tuple[dict, list[float]]:
    """((seed, fold) -> {recording: correct}, per-seed pooled accuracy) of one config's split."""
    runs, acc = {}, []
    for s in seeds:
        right = total = 0
        for j in range(len(folds)):
            got = _outcomes(c, done[(tag, s, j)]).get(split, {})
            key = {k if split == "val" else f"fold{j}/{k}": v for k, v in got.items()}
            runs[(s, j)] = key
            right += sum(key.values())
            total += len(key)
        if total:
            acc.append(right / total)
    return runs, acc


def _decide(c, spec, study, configs, seeds, folds, done) -> dict:
    base_tag = configs[0][0]
    level = verdict.family_level(len(configs) - 1)
    figures, comps = {}, {}
    for tag, _, _ in configs:
        figures[tag] = {split: _pooled(c, done, tag, seeds, folds, split) for split in ("val", "test")}
    for tag, _, _ in configs[1:]:
        comps[tag] = {split: verdict.compare(figures[tag][split][0], figures[base_tag][split][0], level=level)
                      for split in ("val", "test") if figures[tag][split][1] and figures[base_tag][split][1]}
    ranked = [t for t, _, _ in configs[1:] if "val" in comps[t]]
    if not ranked:
        raise ValueError("the confirmation runs recorded no validation predictions to compare")
    best = max(ranked, key=lambda t: comps[t]["val"].delta_mean)
    val = comps[best]["val"]
    outcome = val.outcome
    text = verdict.sentence(int(best), val, len(folds))
    metrics = {}
    for split, comp in comps[best].items():
        metrics.update({verdict_metric(split, "delta_mean"): comp.delta_mean, verdict_metric(split, "ci_low"): comp.ci_low,
                        verdict_metric(split, "ci_high"): comp.ci_high, verdict_metric(split, "detectable"): comp.detectable})
    for tag, is_base in ((best, False), (base_tag, True)):
        for split in ("val", "test"):
            acc = figures[tag][split][1]
            if acc:
                metrics[confirm_metric(split, "mean", baseline=is_base)] = float(np.mean(acc))
                metrics[confirm_metric(split, "std", baseline=is_base)] = float(np.std(acc, ddof=1)) if len(acc) > 1 else 0.0
    _log_verdict(c, spec, outcome, text, metrics, val.method())
    c.set_tag(spec.parent_run_id, CONFIRM_TAG, f"trial {best} and the baseline, seeds {seeds}, {len(folds)} fold(s)")
    kept, params = (best, dict((t, p) for t, p, _ in configs)[best]) if outcome == verdict.IMPROVED else (base_tag, [])
    why = (f"trial {best}, which beat the baseline: {text}" if outcome == verdict.IMPROVED else
           f"the baseline (the default config), kept: {text}")
    _log_best_config(c, spec, params, why)
    run_ids = [done[(kept, s, j)]["run_id"] for s in seeds for j in range(len(folds))]
    log.info("study %s: %s", spec.study_name, text)
    return {"verdict": outcome, "text": text, "trial": int(best), "kept": kept, "seeds": seeds, "folds": len(folds),
            "metrics": metrics, "comparison": val, "test_comparison": comps[best].get("test"), "run_ids": run_ids,
            "level": level, "candidates": [int(t) for t, _, _ in configs[1:]]}


def _log_verdict(c, spec, outcome: str, text: str, metrics: Mapping[str, float], method: str | None = None) -> None:
    for key, v in metrics.items():
        c.log_metric(spec.parent_run_id, key, float(v))
    c.set_tag(spec.parent_run_id, VERDICT_TAG, outcome)
    c.set_tag(spec.parent_run_id, VERDICT_TEXT_TAG, text[:5000])
    if method:
        c.set_tag(spec.parent_run_id, VERDICT_METHOD_TAG, method)


def best_config_yaml(base_overrides: Sequence[str], params: Sequence[str], why: str = "") -> str:
    """The kept config in full as a primary Hydra config (secrets masked, no sweep, where-to-record
    keys back at their defaults), trainable with --config-dir/--config-name."""
    from omegaconf import OmegaConf

    cfg = OmegaConf.to_container(compose([*base_overrides, *params]), resolve=False)
    defaults = OmegaConf.to_container(compose([]), resolve=False)
    cfg.pop("sweep", None)
    cfg["cache_dir"] = defaults["cache_dir"]
    for key in ("uri", "artifact_root"):
        cfg["tracking"][key] = defaults["tracking"][key]
    cfg["hydra"] = {"run": {"dir": "outputs/${now:%Y-%m-%d}/${now:%H-%M-%S}"}, "job": {"chdir": False},
                    "output_subdir": None}
    # where the data lies is this machine's business: the file names no path, the command sets it
    data = cfg.get("data") or {}
    roots = [d for d in [data, *(data.get("sources") or [])] if isinstance(d, dict) and d.get("root")]
    for d in roots:
        d["root"] = None
    head = (f"# The config a snnstudy study recommends: {why}\n" if why else "# The config a snnstudy study recommends.\n")
    head += ("# Train it with\n#   python -m snnstudy --config-dir <this folder> --config-name best_config"
             + (" data.root=DIR" if roots else "") + "\n")
    return head + tracking.redact(OmegaConf.to_yaml(OmegaConf.create(cfg)))


def _log_best_config(c, spec, params: Sequence[str], why: str) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / BEST_CONFIG_ARTIFACT
        path.write_text(best_config_yaml(spec.base_overrides, params, why.replace("\n", " ")))
        c.log_artifact(spec.parent_run_id, str(path))
