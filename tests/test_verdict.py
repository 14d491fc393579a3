"""A study's verdict: subject folds, paired differences and their interval, the three outcomes."""

import numpy as np
import pytest
from omegaconf import OmegaConf

from snnstudy import verdict as v
from snnstudy.compose import compose
from snnstudy.errors import ConfigError


def _runs(p_correct, seeds, rng, shift=0.0, seed_sd=0.0):
    """Planted outcomes: recording r of fold f is right with probability p[f][r] (+ shift), each
    seed moving every recording by its own offset (training noise)."""
    out = {}
    for s in seeds:
        offset = rng.normal(0.0, seed_sd)
        for f, p in p_correct.items():
            q = np.clip(p + shift + offset, 0, 1)
            out[(s, f)] = {f"f{f}-r{i}": bool(rng.random() < q[i]) for i in range(len(q))}
    return out


def _difficulty(rng, folds=2, n=100):
    return {f: rng.uniform(0.3, 0.95, n) for f in range(folds)}


def test_folds_partition_the_training_subjects_and_loso_is_one_per_subject():
    assert v.subject_folds([3, 1, 7, 5], 2) == [[1, 5], [3, 7]]
    assert v.subject_folds([1, 3, 5, 7], 4) == [[1], [3], [5], [7]]
    folds = v.subject_folds(range(10), 3)
    assert sorted(s for f in folds for s in f) == list(range(10)) and {len(f) for f in folds} <= {3, 4}
    for k in (1, 5):
        with pytest.raises(ValueError, match="folds need"):
            v.subject_folds([1, 3, 5, 7], k)


@pytest.mark.parametrize("extra", [[], ["+debug=smoke"]], ids=["embedded", "smoke"])
def test_the_folds_never_hold_a_test_subject(extra):
    from snnstudy.study import study_folds

    cfg = compose(["+sweep=depth_encoding", *extra])
    sweep = {k: v for k, v in OmegaConf.to_container(cfg.sweep).items() if k != "storage"}  # ${hydra:...}
    folds, key = study_folds(cfg, sweep)
    test = set(cfg.data.test_subjects)
    train = set(range(int(cfg.data.n_subjects))) - test
    assert key == "data.val_subjects" and len(folds) == sweep["cv_folds"]
    assert sorted(s for f in folds for s in f) == sorted(train)  # every training subject once, no test subject
    assert not test & {s for f in folds for s in f}
    folds, _ = study_folds(cfg, {**sweep, "cv_folds": "loso"})
    assert folds == [[s] for s in sorted(train)]
    with pytest.raises(ConfigError, match="sweep.cv_folds"):
        study_folds(cfg, {**sweep, "cv_folds": len(train) + 1})


def test_the_folds_of_a_release_come_from_its_index(tmp_path):
    """UTD-MHAD's training half: the folds are its subjects 1, 3, 5, 7 (its test subjects 2, 4, 6,
    8 are in none, present or not)."""
    from pathlib import Path

    from snnstudy.data import training_subjects

    root = Path(__file__).resolve().parents[2] / "shared" / "data" / "utd_mhad_train"
    if not root.is_dir():
        pytest.skip(f"{root} is absent (the shared sample data)")
    cfg = compose(["+experiment=utd_depth", f"data.root={root}", f"cache_dir={tmp_path}"])
    assert training_subjects(cfg.data) == [1, 3, 5, 7]


def test_a_planted_difference_is_improved_and_its_reverse_worse():
    rng = np.random.default_rng(0)
    p = _difficulty(rng)
    base = _runs(p, [1, 2, 3], rng, seed_sd=0.03)
    better = _runs(p, [1, 2, 3], rng, shift=0.15, seed_sd=0.03)
    comp = v.compare(better, base)
    assert comp.outcome == v.IMPROVED and comp.ci_low > 0 and 0.08 < comp.delta_mean < 0.22
    assert comp.n_seeds == 3 and comp.n_recordings == 200 and comp.level == 0.95
    assert v.compare(base, better).outcome == v.WORSE
    text = v.sentence(10, comp, 2)
    assert text.startswith("trial 10 beats the baseline by +") and "95% CI" in text and "3 seeds x 2 folds" in text
    assert 0 < comp.detectable < 0.2  # the smallest detectable difference, from the observed spread


def test_two_seeds_of_one_config_are_no_evidence_at_the_stated_rate():
    """Same config, other seeds: the difference is training noise. "improved" or "worse" may be
    called at most about as often as the interval's 5% allows."""
    calls = 0
    for rep in range(60):
        rng = np.random.default_rng(1000 + rep)
        p = _difficulty(rng)
        a, b = _runs(p, [1, 2, 3], rng, seed_sd=0.04), _runs(p, [1, 2, 3], rng, seed_sd=0.04)
        calls += v.compare(a, b, resamples=2000, seed=rep).outcome != v.NO_EVIDENCE
    assert calls <= 6  # 10% of 60: the nominal 5%, with room for the draw
    rng = np.random.default_rng(7)
    p = _difficulty(rng)
    same = _runs(p, [1, 2], rng)
    comp = v.compare(same, same)
    assert comp.delta_mean == 0 and comp.outcome == v.NO_EVIDENCE
    assert "no configuration beat the baseline with confidence" in v.sentence(3, comp, 2)


def test_more_seeds_and_recordings_detect_smaller_differences():
    rng = np.random.default_rng(3)
    small = v.compare(_runs(_difficulty(rng, n=50), [1, 2], rng, shift=0.05),
                      _runs(_difficulty(rng, n=50), [1, 2], rng))
    rng = np.random.default_rng(3)
    p = _difficulty(rng, n=400)
    large = v.compare(_runs(p, [1, 2, 3, 4], rng, shift=0.05), _runs(p, [1, 2, 3, 4], rng))
    assert large.detectable < small.detectable


def test_runs_must_pair():
    rng = np.random.default_rng(0)
    p = _difficulty(rng, n=10)
    with pytest.raises(ValueError, match="paired runs differ"):
        v.compare(_runs(p, [1, 2], rng), _runs(p, [1, 3], rng))
    a = _runs(p, [1], rng)
    b = {k: dict(list(x.items())[:-1]) for k, x in a.items()}
    with pytest.raises(ValueError, match="no outcome"):
        v.compare(b, a)


def test_a_family_of_candidates_widens_each_interval():
    assert v.family_level(1) == 0.95 and v.family_level(3) == pytest.approx(1 - 0.05 / 3)
    rng = np.random.default_rng(0)
    p = _difficulty(rng)
    a, b = _runs(p, [1, 2], rng, shift=0.05), _runs(p, [1, 2], rng)
    one, three = v.compare(a, b), v.compare(a, b, level=v.family_level(3))
    assert three.ci_high - three.ci_low > one.ci_high - one.ci_low
