"""Statistics a reviewer accepts: intervals for success rates, aggregates
over seeds, and paired tests on one shared episode list.

Pure functions on counts, values and result dicts; no I/O. Every interval
is two-sided at ``level`` (default 95 %).

Which to use
------------
* One evaluation (k of n episodes): :func:`wilson_interval` for the success
  rate. It keeps its coverage near the nominal level at small n and at
  rates near 0 or 1, where the normal ("Wald") interval p ± z sqrt(p(1-p)/n)
  collapses to zero width (Brown, Cai & DasGupta 2001, "Interval
  estimation for a binomial proportion", Statist. Sci. 16(2)).
* Several seeds (training runs) of one configuration: the run is the unit,
  not the episode. :func:`coral.evaluation.metrics.mean_ci` (t-interval),
  :func:`bootstrap_ci` (percentile bootstrap over runs) and :func:`iqm`
  (interquartile mean; Agarwal et al. 2021, "Deep reinforcement learning at
  the edge of the statistical precipice", NeurIPS) summarize the per-seed
  values.
* Two configurations evaluated on one replayed list: the episodes are
  *paired* (same start, goal, lights). :func:`mcnemar_exact_p` tests the
  discordant pairs of one seed; :func:`pooled_mcnemar_p` pools the
  discordant pairs of several seeds into one exact test (see there what it
  assumes). The paper's Fisher exact test on episodes pooled over seeds
  (:func:`coral.evaluation.metrics.fisher_exact_p`) treats every episode of
  every seed as an independent draw of one success probability: it ignores
  the pairing (losing power) and the variation between seeds (overstating
  confidence: ten seeds of 100 episodes look like 1000 independent trials
  although the seeds may disagree far more than binomial noise allows).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Mapping, Sequence

import numpy as np

#: Bootstrap resamples of :func:`bootstrap_ci` (fixed, so a report is reproducible).
BOOTSTRAP_RESAMPLES = 10_000

#: Seed of the bootstrap generator.
BOOTSTRAP_SEED = 0


def _z(level: float) -> float:
    if not 0.0 < level < 1.0:
        raise ValueError(f"level {level}: must lie in (0, 1)")
    from scipy.stats import norm  # type: ignore[import-untyped]

    return float(norm.ppf(0.5 + level / 2.0))


# -- one success rate -----------------------------------------------------------------


@dataclass(frozen=True)
class Proportion:
    """``k`` successes of ``n`` trials with a confidence interval
    (fractions in [0, 1]; ``low``/``high`` None for n = 0)."""

    k: int
    n: int
    low: float | None
    high: float | None
    level: float = 0.95

    @property
    def rate(self) -> float | None:
        return self.k / self.n if self.n else None

    def pct(self) -> tuple[float, float] | None:
        """(low, high) in percent."""
        return None if self.low is None or self.high is None else (100.0 * self.low, 100.0 * self.high)

    def as_dict(self) -> dict[str, Any]:
        p = self.pct()
        return {"k": self.k, "n": self.n, "low_pct": p[0] if p else None, "high_pct": p[1] if p else None,
                "level": self.level}


def wilson_interval(k: int, n: int, level: float = 0.95) -> Proportion:
    """Wilson score interval for ``k`` successes of ``n`` (Wilson 1927, JASA
    22(158)). With p = k/n and z the standard normal's (1+level)/2 quantile::

        centre = (p + z²/(2n)) / (1 + z²/n)
        half   = z / (1 + z²/n) * sqrt(p(1-p)/n + z²/(4n²))
        [centre - half, centre + half]

    (the inverted score test, no continuity correction; equal to
    ``scipy.stats.binomtest(k, n).proportion_ci(level, "wilson")``). It never
    leaves [0, 1] and is not empty at k = 0 or k = n: 0 of 100 gives
    [0, 3.7 %], 100 of 100 gives [96.3 %, 100 %]. n = 0: no interval."""
    if isinstance(k, bool) or isinstance(n, bool) or not 0 <= k <= n:
        raise ValueError(f"wilson_interval: k = {k!r} not in [0, n = {n!r}]")
    if n == 0:
        return Proportion(0, 0, None, None, level)
    z = _z(level)
    p = k / n
    z2n = z * z / n
    centre = (p + z2n / 2.0) / (1.0 + z2n)
    half = z / (1.0 + z2n) * math.sqrt(p * (1.0 - p) / n + z * z / (4.0 * n * n))
    # Exact at the ends (rounding could leave 1e-17 below 0 or above 1).
    low = 0.0 if k == 0 else max(0.0, centre - half)
    high = 1.0 if k == n else min(1.0, centre + half)
    return Proportion(k, n, low, high, level)


# -- across seeds ------------------------------------------------------------------------


def _values(values: Sequence[float | None]) -> list[float]:
    return [float(v) for v in values if v is not None]


def iqm(values: Sequence[float | None]) -> float | None:
    """Interquartile mean: the mean of the middle 50 % of the sorted values,
    the observations at the quartile boundaries weighted by the fraction of
    them that lies inside (None values left out; None when none remain).

    Each of the n sorted values x_(1) <= ... <= x_(n) holds probability mass
    1/n on [(i-1)/n, i/n]; value i gets weight w_i = |[(i-1)/n, i/n] ∩
    [1/4, 3/4]| and IQM = Σ w_i x_(i) / (1/2). So

    * n = 1: x_(1); n = 2: (x_(1) + x_(2)) / 2;
    * n = 3: (x_(1) + 4 x_(2) + x_(3)) / 6 (weights 1/12, 1/3, 1/12);
    * n = 4: (x_(2) + x_(3)) / 2;
    * n = 5: (3 x_(2) + 4 x_(3) + 3 x_(4)) / 10.

    When n is a multiple of 4 this equals rliable's ``aggregate_iqm``
    (``scipy.stats.trim_mean(x, 0.25)``, see :func:`trimmed_mean_25`);
    otherwise scipy cuts floor(n/4) values from each end with no fractional
    weights, which at n = 3 is the plain mean of all three."""
    xs = sorted(_values(values))
    n = len(xs)
    if n == 0:
        return None
    total = 0.0
    for i, x in enumerate(xs):
        lo, hi = max(i / n, 0.25), min((i + 1) / n, 0.75)
        if hi > lo:
            total += (hi - lo) * x
    return total / 0.5


def trimmed_mean_25(values: Sequence[float | None]) -> float | None:
    """rliable's ``aggregate_iqm``: ``scipy.stats.trim_mean(values, 0.25)``,
    i.e. the mean after dropping floor(n/4) values at each end (n = 3: the
    mean of all three; n = 4: the mean of the middle two)."""
    xs = _values(values)
    if not xs:
        return None
    from scipy.stats import trim_mean

    return float(trim_mean(xs, 0.25))


@dataclass(frozen=True)
class BootstrapCI:
    """A statistic over runs with its percentile-bootstrap interval
    (``low``/``high`` None for fewer than two values)."""

    estimate: float | None
    low: float | None
    high: float | None
    n: int
    resamples: int
    level: float = 0.95

    def as_dict(self) -> dict[str, Any]:
        return {"estimate": self.estimate, "low": self.low, "high": self.high, "n": self.n,
                "resamples": self.resamples, "level": self.level}


def bootstrap_ci(values: Sequence[float | None], level: float = 0.95, resamples: int = BOOTSTRAP_RESAMPLES,
                 seed: int = BOOTSTRAP_SEED, statistic: str = "mean") -> BootstrapCI:
    """Percentile bootstrap over runs (Efron & Tibshirani 1993, ch. 13):
    draw ``resamples`` samples of size n with replacement from the n
    per-run values (``numpy.random.default_rng(seed)``, so the same values
    give the same interval), compute ``statistic`` ("mean" or "iqm") of each,
    and return the (1-level)/2 and (1+level)/2 quantiles of those
    (``numpy.quantile``, linear interpolation).

    With few runs the percentile bootstrap under-covers: it can never reach
    beyond the observed range, and at n = 3 the resampled means take only 10
    distinct values. :func:`coral.evaluation.metrics.mean_ci`'s t-interval
    is wider there and is what the report tables print; use this one for
    statistics with no t-interval (the IQM) or for n >= ~10 runs."""
    xs = _values(values)
    n = len(xs)
    if statistic not in ("mean", "iqm"):
        raise ValueError(f"bootstrap_ci: statistic {statistic!r} is not 'mean' or 'iqm'")
    if resamples < 1:
        raise ValueError(f"bootstrap_ci: resamples {resamples} must be >= 1")
    if n == 0:
        return BootstrapCI(None, None, None, 0, resamples, level)
    est = sum(xs) / n if statistic == "mean" else iqm(xs)
    if n == 1:
        return BootstrapCI(est, None, None, 1, resamples, level)
    _z(level)  # checks level
    arr = np.asarray(xs, dtype=np.float64)
    rng = np.random.default_rng(seed)
    samples = arr[rng.integers(0, n, size=(resamples, n))]
    if statistic == "mean":
        stats = samples.mean(axis=1)
    else:
        stats = np.array([iqm(list(row)) for row in samples], dtype=np.float64)
    lo, hi = np.quantile(stats, [(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    return BootstrapCI(est, float(lo), float(hi), n, resamples, level)


# -- paired comparisons on one list --------------------------------------------------------


@dataclass(frozen=True)
class Paired:
    """Outcomes of two policies on the same episodes: ``both`` succeeded,
    ``only_a``, ``only_b`` (the discordant pairs), ``neither``."""

    both: int
    only_a: int
    only_b: int
    neither: int

    @property
    def n(self) -> int:
        return self.both + self.only_a + self.only_b + self.neither

    @property
    def discordant(self) -> int:
        return self.only_a + self.only_b


class PairingError(ValueError):
    """Two result lists do not cover the same episodes."""


def _by_index(results: Sequence[Mapping[str, Any]], what: str) -> dict[int, Mapping[str, Any]]:
    out: dict[int, Mapping[str, Any]] = {}
    for pos, r in enumerate(results):
        i = r.get("index")
        if isinstance(i, bool) or not isinstance(i, int):
            raise PairingError(f"{what}: result {pos} has no integer 'index'")
        if i in out:
            raise PairingError(f"{what}: index {i} appears twice")
        out[i] = r
    return out


def pair_results(a: Sequence[Mapping[str, Any]], b: Sequence[Mapping[str, Any]]) -> Paired:
    """Pairs two evaluations of one episode list by the episode's list
    ``index`` and counts the success combinations. Both must hold the same
    indices, and where both results carry ``episode_seed`` it must agree
    (the same list); otherwise :class:`PairingError`."""
    ia, ib = _by_index(a, "a"), _by_index(b, "b")
    if set(ia) != set(ib):
        only = sorted(set(ia) ^ set(ib))
        raise PairingError(f"the evaluations cover different episodes (indices {only[:5]}"
                           f"{'...' if len(only) > 5 else ''} in only one of them)")
    both = only_a = only_b = neither = 0
    for i in sorted(ia):
        ra, rb = ia[i], ib[i]
        sa, sb = ra.get("episode_seed"), rb.get("episode_seed")
        if sa is not None and sb is not None and sa != sb:
            raise PairingError(f"episode {i}: episode_seed {sa} in one evaluation, {sb} in the other "
                               "(not one episode list)")
        x, y = bool(ra["success"]), bool(rb["success"])
        if x and y:
            both += 1
        elif x:
            only_a += 1
        elif y:
            only_b += 1
        else:
            neither += 1
    return Paired(both, only_a, only_b, neither)


def mcnemar_exact_p(only_a: int, only_b: int) -> float:
    """Two-sided exact McNemar test (McNemar 1947, Psychometrika 12(2);
    the exact form: the binomial sign test on the discordant pairs). Under
    H0 (the two policies succeed on an episode with the same probability)
    each of the d = only_a + only_b discordant pairs falls either way with
    probability 1/2, so::

        p = min(1, 2 * P[Bin(d, 1/2) <= min(only_a, only_b)])

    (= ``scipy.stats.binomtest(only_a, d, 0.5).pvalue``); d = 0 gives 1.
    Concordant pairs carry no information about the difference."""
    for name, v in (("only_a", only_a), ("only_b", only_b)):
        if isinstance(v, bool) or not isinstance(v, int) or v < 0:
            raise ValueError(f"mcnemar_exact_p: {name} {v!r} is not an integer >= 0")
    d = only_a + only_b
    if d == 0:
        return 1.0
    from scipy.stats import binom

    return min(1.0, 2.0 * float(binom.cdf(min(only_a, only_b), d, 0.5)))


def pooled_mcnemar_p(pairs: Sequence[Paired]) -> float | None:
    """One exact McNemar test over the discordant pairs of several seeds
    (each seed a stratum: seed s of one configuration against seed s of
    the other, on the same list): ``mcnemar_exact_p(Σ only_a, Σ only_b)``.

    Under H0 every discordant pair, in every stratum, falls either way with
    probability 1/2 independently (the seeds are independent trainings), so
    the summed count is again Bin(Σd, 1/2): the test is exact, and it is the
    exact conditional form of the stratified (Mantel–Haenszel) test for
    matched pairs. It asks "does one configuration win more discordant
    episodes", weighting seeds by their discordant pairs; it does not
    measure how much the seeds disagree (that is the seed-level CI's job).
    None for no pairs."""
    if not pairs:
        return None
    return mcnemar_exact_p(sum(p.only_a for p in pairs), sum(p.only_b for p in pairs))
