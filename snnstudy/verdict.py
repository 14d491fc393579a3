"""Whether a study's best beats its baseline: folds of the training subjects, paired differences
over seeds x recordings, a bootstrap interval, and the smallest difference the design detects.

Pure numpy: the study calls it with the confirmation runs' per-recording outcomes, and the tests
call it with planted ones. Why this method: one validation subject of 50 recordings gives one
run a standard error near 6.5 points, and picking the top of many trials on that noise picks the
luckiest. Pooling every training recording (subject folds) and re-training the baseline with the
same seeds and folds as the best leaves only the difference the configs make, paired recording by
recording, and the interval says whether it is told apart from zero.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

METHOD = ("paired hierarchical bootstrap over seeds and recordings (seeds resampled, then recordings, "
          "{n:,} resamples, percentile interval)")
IMPROVED, NO_EVIDENCE, WORSE = "improved", "no evidence", "worse"
#: z-scores of a two-sided 5% test and of 80% power: the smallest detectable difference is
#: (z_alpha/2 + z_beta) standard errors.
_Z_ALPHA, _Z_POWER = 1.959964, 0.841621


def subject_folds(subjects: Sequence[int], k: int) -> list[list[int]]:
    """``k`` folds of the training subjects, dealt round-robin in sorted order (so each fold's
    size differs by at most one); ``k`` = the number of subjects is leave-one-subject-out."""
    subjects = sorted(set(int(s) for s in subjects))
    if not 2 <= k <= len(subjects):
        raise ValueError(f"{k} folds need 2 to {len(subjects)} training subjects, there are {subjects}")
    return [subjects[i::k] for i in range(k)]


@dataclass(frozen=True)
class Comparison:
    """The paired difference candidate - baseline, in accuracy (0..1)."""

    delta_mean: float
    ci_low: float
    ci_high: float
    se: float  # the bootstrap standard error of delta_mean
    n_seeds: int
    n_recordings: int
    level: float  # the interval's coverage, e.g. 0.95 (lower when several candidates were compared)
    resamples: int

    @property
    def outcome(self) -> str:
        if self.ci_low > 0:
            return IMPROVED
        if self.ci_high < 0:
            return WORSE
        return NO_EVIDENCE

    @property
    def detectable(self) -> float:
        """The smallest true difference this design finds with 80% power at the 5% level, from
        the observed spread (its standard error)."""
        return (_Z_ALPHA + _Z_POWER) * self.se

    def method(self) -> str:
        return METHOD.format(n=self.resamples)

    def points(self) -> str:
        """``+6.1 points (95% CI +2.0 to +10.2)``."""
        return (f"{100 * self.delta_mean:+.1f} points ({100 * self.level:.0f}% CI {100 * self.ci_low:+.1f} to "
                f"{100 * self.ci_high:+.1f})")


Outcomes = Mapping[tuple[int, int], Mapping[str, bool]]  # {(seed, fold): {recording key: correct}}


def _by_fold(runs: Outcomes, seeds: list[int], fold: int, keys: list[str]) -> np.ndarray:
    out = np.zeros((len(seeds), len(keys)), dtype=np.float64)
    for i, s in enumerate(seeds):
        got = runs[(s, fold)]
        missing = sorted(set(keys) ^ set(got))
        if missing:
            raise ValueError(f"seed {s}, fold {fold}: no outcome for {len(missing)} recording(s) the other runs "
                             f"of the fold scored, e.g. {missing[0]}")
        out[i] = [float(got[k]) for k in keys]
    return out


def compare(candidate: Outcomes, baseline: Outcomes, level: float = 0.95, resamples: int = 10_000,
            seed: int = 0) -> Comparison:
    """Paired comparison of two configs trained with the same seeds on the same subject folds.

    ``candidate[(seed, fold)][recording] = correct`` for every recording that fold's model
    scored. The difference is taken recording by recording within a (seed, fold) pair; its mean
    pools every recording of every fold. The interval resamples, within each fold, the seeds (the
    training noise: each fold's runs are trained independently) and the recordings (the data),
    both with replacement; the folds keep their sizes, and every resample stays paired.
    """
    if set(candidate) != set(baseline):
        raise ValueError(f"paired runs differ: {sorted(candidate)} vs {sorted(baseline)}")
    if not candidate:
        raise ValueError("no runs to compare")
    folds = sorted({f for _, f in candidate})
    seeds = sorted({s for s, _ in candidate})
    if set(candidate) != {(s, f) for s in seeds for f in folds}:
        raise ValueError(f"every seed needs a run on every fold: have {sorted(candidate)}")
    rng = np.random.default_rng(seed)
    total = np.zeros(resamples)
    point, n_all = 0.0, 0
    for f in folds:
        keys = sorted(candidate[(seeds[0], f)])
        d = _by_fold(candidate, seeds, f, keys) - _by_fold(baseline, seeds, f, keys)  # seeds x recordings
        n = len(keys)
        if n == 0:
            continue
        # recordings: one count vector per resample, shared by the seeds (a recording's seeds
        # stay together); then the seeds, with replacement
        weights = rng.multinomial(n, np.full(n, 1.0 / n), size=resamples).T  # n x B, columns sum to n
        per_seed = d @ weights  # seeds x B: each seed's summed difference on the resampled recordings
        picks = rng.integers(0, len(seeds), size=(resamples, len(seeds)))
        total += per_seed[picks, np.arange(resamples)[:, None]].mean(axis=1)
        point += d.sum() / len(seeds)
        n_all += n
    if n_all == 0:
        raise ValueError("no recordings to compare")
    boot = total / n_all
    alpha = 1.0 - level
    low, high = np.quantile(boot, [alpha / 2, 1 - alpha / 2])
    return Comparison(float(point / n_all), float(low), float(high), float(boot.std(ddof=1)), len(seeds), n_all,
                      float(level), int(resamples))


def family_level(n_candidates: int, level: float = 0.95) -> float:
    """Bonferroni: when the best of ``n`` confirmed candidates is reported, each interval is
    widened so that the family's chance of a false "improved" stays at 1 - ``level``."""
    return 1.0 - (1.0 - level) / max(1, n_candidates)


def sentence(trial: int, comp: Comparison, folds: int, baseline_best: bool = False) -> str:
    """The verdict as the summary and the report lead with it."""
    design = f"over {comp.n_seeds} seeds x {folds} folds ({comp.n_recordings} validation recordings)"
    if baseline_best:
        return f"the baseline stayed best: no trial other than the default config completed ({design})"
    if comp.outcome == IMPROVED:
        return f"trial {trial} beats the baseline by {comp.points()} {design}"
    if comp.outcome == WORSE:
        return f"trial {trial} is worse than the baseline: {comp.points()} {design}; the baseline is kept"
    return (f"no configuration beat the baseline with confidence: trial {trial} (the best besides the baseline) "
            f"{comp.points()} {design}; the baseline is kept")
