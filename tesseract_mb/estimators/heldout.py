"""Judging a fit without the truth: metrics on held-out transitions, next to the tabular baseline.

A researcher's own data come without a true model, so a fit is judged the way any
predictive model is: on transitions it did not see. `split_holdout` sets aside a random
fraction of the transitions; `heldout_metrics` scores a fitted model on them:

- **reward RMSE**: sqrt(mean_t (r_t - R-hat(s_t)(u_t))^2), in the rewards' own units. With
  noisy rewards even the true model has the noise's RMSE, so compare methods, not zero.
- **next-state log-likelihood**: mean_t log P-hat(s_{t+1} | s_t, u_t), higher is better.
  CP estimates can have slightly negative entries and a tabular estimate has zeros, so every
  row is first clipped at `PROB_FLOOR` and renormalised (how often that changed a row is
  reported as ``clipped_fraction``).
- **next-state TV error**: for every distinct held-out (s, u), the total-variation distance
  between P-hat(.|s, u) (clipped and renormalised) and the empirical next-state distribution
  of the held-out transitions at (s, u), averaged with the transitions' counts as weights.
  With one transition per (s, u) it is 1 - P-hat(s'|s, u); sampling noise keeps it above
  zero for any model, so again compare methods.

`heldout_report` fits the requested methods (each with its own options, as it would be
saved) and the baseline, labelled ``"baseline"``: the tabular estimate with the state's mean
reward and next-state frequencies at unseen joint actions, the best a method that ignores
tensor structure can do there. All are fitted on the same training split and scored on the
same held-out split. Everything is vectorised over transitions: the model is
evaluated at the held-out (s, u) only (`Model.reward_at`, `Model.next_state_probs`).
"""

from __future__ import annotations

import functools
import math
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
from numpy.typing import NDArray

from .. import _parallel
from .._validation import (
    MAX_RANK,
    NONE,
    SEED,
    Checked,
    Implements,
    Instance,
    Int,
    Options,
    Real,
    as_generator,
    check_choice,
    validate_params,
)
from ..exceptions import ConvergenceWarning, InsufficientDataWarning
from ..protocols import Model
from ..sampling import Dataset
from ..sparse import row_keys
from .model import MAX_JOBS
from .observations import Observations, StateObservations
from .registry import ESTIMATORS, fit_model
from .stored import MERGE_ROWS, state_keys, state_rows
from .tabular import _state_fills, _state_tables

__all__ = [
    "BASELINE",
    "BASELINE_METHOD",
    "BASELINE_OPTIONS",
    "PROB_FLOOR",
    "HeldoutMetrics",
    "HeldoutReport",
    "heldout_metrics",
    "heldout_report",
    "score_heldout",
    "split_holdout",
]

#: Probabilities below this are raised to it (and the row renormalised) before scoring.
PROB_FLOOR = 1e-6
#: The label of the baseline every report includes, its method and its options (the state's
#: means at unseen joint actions); it is fitted whatever the methods asked for.
BASELINE = "baseline"
BASELINE_METHOD = "tabular"
BASELINE_OPTIONS: Mapping[str, str] = {"reward_fill": "mean", "transition_fill": "marginal"}


@dataclass(frozen=True)
class HeldoutMetrics:
    """One fitted model scored on held-out transitions.

    Attributes
    ----------
    method : str
    reward_rmse : float
        sqrt(mean (r_t - R-hat(s_t, u_t))^2); lower is better.
    next_state_loglik : float
        mean log P-hat(s_{t+1} | s_t, u_t) after clipping at `PROB_FLOOR`; higher is better.
    next_state_tv : float
        Count-weighted mean TV between P-hat(.|s, u) and the held-out next-state frequencies
        at every distinct held-out (s, u); lower is better.
    clipped_fraction : float
        Fraction of held-out transitions whose row P-hat(.|s, u) had an entry below
        `PROB_FLOOR` or did not sum to one (so was not a distribution as fitted).
    fit_seconds : float
        Time of the fit on the training split.
    """

    method: str
    reward_rmse: float
    next_state_loglik: float
    next_state_tv: float
    clipped_fraction: float
    fit_seconds: float = math.nan


@dataclass(frozen=True)
class HeldoutReport:
    """Held-out metrics of every method fitted, the tabular baseline last.

    Attributes
    ----------
    metrics : tuple of HeldoutMetrics
    n_train, n_test : int
        Transitions in the training and held-out splits.
    holdout : float
        The fraction held out.
    fit_warnings : tuple of (str, str)
        (method, message) of every `InsufficientDataWarning` and `ConvergenceWarning` of
        the fits on the training split: reported here instead of shown.
    """

    metrics: tuple[HeldoutMetrics, ...]
    n_train: int
    n_test: int
    holdout: float
    fit_warnings: tuple[tuple[str, str], ...] = ()

    def get(self, method: str) -> HeldoutMetrics:
        """The metrics of ``method``."""
        for m in self.metrics:
            if m.method == method:
                return m
        raise KeyError(
            f"No held-out metrics for {method!r}; the report has "
            f"{[m.method for m in self.metrics]}."
        )

    @property
    def baseline(self) -> HeldoutMetrics:
        """The tabular baseline's metrics."""
        return self.metrics[-1]

    def comparison(self, method: str) -> str:
        """One sentence: how ``method``'s held-out reward RMSE compares with the baseline's."""
        m, b = self.get(method), self.baseline
        if not (math.isfinite(m.reward_rmse) and math.isfinite(b.reward_rmse)):
            return f"{method}: held-out reward RMSE not comparable with {b.method}'s."
        diff = m.reward_rmse - b.reward_rmse
        rel = diff / b.reward_rmse if b.reward_rmse > 0 else (0.0 if diff == 0 else math.inf)
        if abs(rel) < 5e-4:
            verdict = "about equal"
        elif rel < 0:
            verdict = f"{abs(rel):.1%} lower: {method} predicts held-out rewards better"
        elif math.isinf(rel):
            verdict = f"higher: {method} predicts held-out rewards worse (the baseline's is 0)"
        else:
            verdict = f"{rel:.1%} higher: {method} predicts held-out rewards worse"
        return (
            f"{method}: held-out reward RMSE {m.reward_rmse:.4g} vs the {b.method} "
            f"{b.reward_rmse:.4g} ({verdict}); next-state log-likelihood "
            f"{m.next_state_loglik:.4g} vs {b.next_state_loglik:.4g}."
        )

    def summary(self) -> dict[str, Any]:
        """JSON-ready dict: the split sizes and every method's metrics."""
        return {
            "n_train": self.n_train,
            "n_test": self.n_test,
            "holdout": self.holdout,
            "baseline": self.baseline.method,
            "metrics": [asdict(m) for m in self.metrics],
        }


_DATASET = Instance(Dataset, "a Dataset")
_FRACTION = Real(0.0, 1.0, low_open=True, high_open=True)


def _test_count(n: int, fraction: float, name: str, func: str) -> int:
    """Transitions held out of ``n`` at ``fraction``; both splits must be non-empty."""
    n_test = int(round(fraction * n))
    if n_test < 1 or n_test >= n:
        raise ValueError(
            f"The {name!r} parameter of {func} ({fraction}) leaves {n_test} of {n} transitions "
            "for testing; both splits need at least one."
        )
    return n_test


@validate_params(dataset=_DATASET, fraction=_FRACTION, rng=SEED)
def split_holdout(
    dataset: Dataset, fraction: float, *, rng: int | np.random.Generator | None = None
) -> tuple[Dataset, Dataset]:
    """(train, test): a random ``fraction`` of the transitions held out, in recording order.

    Raises
    ------
    ValueError
        If either split would be empty.
    """
    n = dataset.n_samples
    n_test = _test_count(n, fraction, "fraction", "split_holdout")
    test = np.zeros(n, dtype=bool)
    test[as_generator(rng).permutation(n)[:n_test]] = True
    return dataset.subset(~test), dataset.subset(test)


def _clipped_rows(p: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Rows clipped at PROB_FLOOR and renormalised, and which rows that changed."""
    bad = (p < PROB_FLOOR).any(axis=1) | (np.abs(p.sum(axis=1) - 1.0) > 1e-9)
    q = np.maximum(p, PROB_FLOOR)
    return q / q.sum(axis=1, keepdims=True), bad


_SAMPLES = Instance((Dataset, Observations), "a Dataset, or its grouping (Observations)")


@validate_params(
    model=Implements(Model, "a Model (an MMDP or a fitted model)"),
    test=_SAMPLES,
    method=Instance(str, "a str"),
)
def heldout_metrics(
    model: Model, test: Dataset | Observations, *, method: str = ""
) -> HeldoutMetrics:
    """Score ``model`` on the transitions of ``test`` (see the module docstring).

    ``test`` may be their grouping (`Observations`, e.g. of a log streamed in chunks): the
    same metrics from the per-(s, u) sums (the reward RMSE's squares summed per (s, u) as
    sum r^2 - 2 R-hat sum r + N R-hat^2, equal to the per-sample sum up to rounding).
    """
    if test.n_samples == 0:
        raise ValueError("The 'test' parameter of heldout_metrics holds no transitions.")
    shape = tuple(test.shape if isinstance(test, Observations) else test.action_shape)
    if (model.n_states, tuple(model.action_shape)) != (test.n_states, shape):
        raise ValueError(
            f"The model has {model.n_states} states and joint actions {model.action_shape}; "
            f"the test data have {test.n_states} and {shape}."
        )
    label = method or getattr(model, "method", type(model).__name__)
    if isinstance(test, Observations):
        return _grouped_metrics(model, test, label)
    r_hat = model.reward_at(test.states, test.actions)
    rmse = float(np.sqrt(np.mean((test.rewards - r_hat) ** 2)))
    p, clipped = _clipped_rows(model.next_state_probs(test.states, test.actions))
    loglik = float(np.mean(np.log(p[np.arange(test.n_samples), test.next_states])))
    # Empirical next-state frequencies per distinct held-out (s, u), one sort of the keys.
    keys = row_keys(
        np.concatenate([test.states[:, None], test.actions], axis=1),
        (test.n_states, *test.action_shape),
    )
    _, first, inverse, counts = np.unique(
        keys, return_index=True, return_inverse=True, return_counts=True
    )
    inverse = inverse.ravel()
    ns = test.n_states
    hits = np.bincount(inverse * ns + test.next_states, minlength=counts.size * ns)
    freq = hits.reshape(counts.size, ns) / counts[:, None]
    tv = 0.5 * np.abs(p[first] - freq).sum(axis=1)
    return HeldoutMetrics(
        method=label,
        reward_rmse=rmse,
        next_state_loglik=loglik,
        next_state_tv=float(np.sum(tv * counts) / counts.sum()),
        clipped_fraction=float(np.mean(clipped)),
    )


def _grouped_metrics(model: Model, test: Observations, label: str) -> HeldoutMetrics:
    """`heldout_metrics` from the per-(s, u) sums of the held-out transitions."""

    def predict(o: StateObservations) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        st, coords = np.full(o.n_distinct, o.state, dtype=np.int64), o.coords
        return model.reward_at(st, coords), model.next_state_probs(st, coords)

    return _metrics_of_sums(_grouped_sums(predict, test.states), test.n_samples, label)


#: R-hat and P-hat of a held-out state's observed joint actions (coords order).
_Predict = Callable[[StateObservations], tuple[NDArray[np.float64], NDArray[np.float64]]]


def _grouped_sums(
    predict: _Predict,
    states: Sequence[StateObservations],
    sums: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """The sums behind `_grouped_metrics` over ``states`` (held-out groupings): squared
    reward error, next-state log-likelihood, TV and clipped, weighted by the counts; added
    to ``sums`` (in place) if given.

    A state is scored `MERGE_ROWS` rows at a time (read from its files if stored): no
    (m, |S|) predictions of a large state are held."""
    sums = np.zeros(4) if sums is None else sums
    for state in states:
        for lo in range(0, state.n_distinct, MERGE_ROWS):
            o = state_rows(state, lo, lo + MERGE_ROWS)
            r_hat, probs = predict(o)
            r_hat = np.asarray(r_hat, dtype=float)
            counts = o.counts
            sums[0] += float(
                np.sum(o.reward_sq_sum - 2.0 * r_hat * o.reward_sum + counts * r_hat**2)
            )
            p, bad = _clipped_rows(probs)
            sums[1] += float(np.sum(o.next_counts * np.log(p)))
            sums[2] += float(np.sum(0.5 * np.abs(p - o.next_freq).sum(axis=1) * counts))
            sums[3] += float(np.sum(bad * counts))
    return sums


def _metrics_of_sums(sums: NDArray[np.float64], n: int, label: str) -> HeldoutMetrics:
    sq, loglik, tv, clipped = (float(x) for x in sums)
    return HeldoutMetrics(
        method=label,
        reward_rmse=math.sqrt(max(sq, 0.0) / n),
        next_state_loglik=loglik / n,
        next_state_tv=tv / n,
        clipped_fraction=clipped / n,
    )


def _grouped_baseline(train: Observations, test: Observations) -> tuple[HeldoutMetrics, float]:
    """The baseline of two groupings fitted and scored a state at a time (and its fit's
    seconds): a tabular table of state s depends on the samples of s alone
    (`tesseract_mb.estimators.tabular._state_tables`), so this is `heldout_metrics` of the
    baseline fitted on all of ``train``, to the last bit, without holding every state's
    table, nor a whole table of a large state (`_baseline_predict`; stored groupings:
    `tesseract_mb.estimators.stored`)."""
    sums, seconds = np.zeros(4), [0.0]
    for s in range(train.n_states):
        o = train.states[s]
        start = time.perf_counter()
        fills = _state_fills(o, o.n_samples, train.n_states, **BASELINE_OPTIONS)
        keys = state_keys(o)
        seconds[0] += time.perf_counter() - start
        predict = functools.partial(_baseline_predict, o, fills, keys, train.n_states, seconds)
        _grouped_sums(predict, [test.states[s]], sums)  # in the order of heldout_metrics'
    return _metrics_of_sums(sums, test.n_samples, BASELINE), seconds[0]


def _baseline_predict(
    o: StateObservations,
    fills: tuple[float, NDArray[np.float64]],
    keys: NDArray[Any],
    ns: int,
    seconds: list[float],
    held: StateObservations,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """The tabular baseline of training state ``o`` (``keys`` its joint actions' keys) at
    ``held``'s joint actions (ascending), from tables of `MERGE_ROWS` of ``o``'s rows at a
    time: a held-out joint action observed in training lies in the range of ``o``'s rows
    it is matched against, the others take the fills, so every value is the whole table's.
    ``seconds`` adds up the time spent making the tables."""
    q = row_keys(held.coords, held.shape)
    r_hat, probs = np.empty(held.n_distinct), np.empty((held.n_distinct, ns))
    if q.size == 0:
        return r_hat, probs
    a, b = int(np.searchsorted(keys, q[0])), int(np.searchsorted(keys, q[-1], side="right"))
    starts = list(range(a, b, MERGE_ROWS)) or [a]
    cuts = [0, *np.searchsorted(q, keys[starts[1:]]).tolist(), q.size]
    for j, lo in enumerate(starts):
        start = time.perf_counter()
        part = state_rows(o, lo, min(lo + MERGE_ROWS, b))
        rewards, transitions = _state_tables(part, o.n_samples, ns, **BASELINE_OPTIONS, fills=fills)
        seconds[0] += time.perf_counter() - start
        where = held.coords[cuts[j] : cuts[j + 1]]
        r_hat[cuts[j] : cuts[j + 1]] = rewards.evaluate(where)
        probs[cuts[j] : cuts[j + 1]] = transitions.evaluate(where)
    return r_hat, probs


_RANK = (Int(1, MAX_RANK), Options(("auto",)), NONE)


def _check_methods(methods: Any, options: Mapping[str, Any] | None, f: str) -> None:
    """Check that ``methods`` are registered names and ``options`` map such names to mappings."""
    if isinstance(methods, str | bytes) or not isinstance(methods, Sequence):
        raise TypeError(
            f"The 'methods' parameter of {f} must be a sequence of registered estimator names. "
            f"Got {methods!r} instead."
        )
    names = tuple(ESTIMATORS)
    if len(methods) == 0:
        raise ValueError(
            f"The 'methods' parameter of {f} must name at least one estimator (the tabular "
            "baseline is always scored beside them)."
        )
    for name in methods:
        check_choice(name, "methods", names, func=f)
    for name, opts in (options or {}).items():
        if name not in names:
            raise ValueError(
                f"The 'options' parameter of {f} must map registered methods (one of "
                f"{', '.join(repr(n) for n in names)}) to their options. Got options for "
                f"{name!r} instead."
            )
        if not isinstance(opts, Mapping):
            raise TypeError(
                f"The 'options' parameter of {f} must map each method to a mapping of its "
                f"options. Got {opts!r} for {name!r} instead."
            )


#: The constraints `heldout_report` and `score_heldout` share.
_REPORT_PARAMS: dict[str, Any] = {
    "methods": Checked("a sequence of registered estimator names"),
    "holdout": _FRACTION,
    "reward_rank": _RANK,
    "transition_rank": _RANK,
    "options": (Instance(Mapping, "a mapping of method name to its options"), NONE),
    "n_jobs": Int(1, MAX_JOBS),
    "rng": SEED,
}


@validate_params(dataset=_DATASET, **_REPORT_PARAMS)
def heldout_report(
    dataset: Dataset,
    methods: Sequence[str],
    *,
    holdout: float = 0.1,
    reward_rank: int | None = None,
    transition_rank: int | None = None,
    options: Mapping[str, Mapping[str, Any]] | None = None,
    n_jobs: int = 1,
    rng: int | np.random.Generator | None = None,
) -> HeldoutReport:
    """Fit ``methods`` and the tabular baseline on one split, score them on the other.

    Parameters
    ----------
    dataset : Dataset
    methods : sequence of str
        Registered estimator names (`tesseract_mb.estimators.registry`); each is fitted with
        its own ``options`` (its registry defaults otherwise).
    holdout : float in (0, 1), default 0.1
        Fraction of the transitions held out (at random).
    reward_rank, transition_rank : int >= 1, optional
        For the methods that use ranks.
    options : mapping of method name to its options, optional
    n_jobs : int >= 1, default 1
        Threads of every fit (`fit_model`'s ``n_jobs``; the same fits for every value).
    rng : int, Generator or None
        Drives the split and the fits (one stream each, a method's the same whichever other
        methods are asked for).

    Returns
    -------
    HeldoutReport
        One `HeldoutMetrics` per method, then the baseline's (labelled ``"baseline"``).

    Examples
    --------
    >>> from tesseract_mb import generate_mmdp, sample_transitions, uniform_policy
    >>> m = generate_mmdp(3, 4, 2, rng=0)
    >>> data = sample_transitions(m, uniform_policy(2, 3, 4), 3000, rng=1)
    >>> rep = heldout_report(data, ["als"], reward_rank=2, transition_rank=2, rng=0)
    >>> [x.method for x in rep.metrics], rep.n_test
    (['als', 'baseline'], 300)
    """
    f = "heldout_report"
    _check_methods(methods, options, f)
    _test_count(dataset.n_samples, holdout, "holdout", f)  # before any fit
    gen = as_generator(rng)
    # One stream per registered method (and the baseline), so a method's fit does not depend
    # on which others are asked for.
    split_rng, *streams = gen.spawn(2 + len(ESTIMATORS))
    train, test = split_holdout(dataset, holdout, rng=split_rng)
    return _score(
        train, test, methods, holdout, reward_rank, transition_rank, options, n_jobs, streams
    )


@validate_params(train=_SAMPLES, test=_SAMPLES, **_REPORT_PARAMS)
def score_heldout(
    train: Dataset | Observations,
    test: Dataset | Observations,
    methods: Sequence[str],
    *,
    holdout: float,
    reward_rank: int | str | None = None,
    transition_rank: int | str | None = None,
    options: Mapping[str, Mapping[str, Any]] | None = None,
    n_jobs: int = 1,
    rng: int | np.random.Generator | None = None,
) -> HeldoutReport:
    """`heldout_report` on a split made elsewhere: ``methods`` and the baseline fitted on
    ``train`` and scored on ``test``, either of which may be a grouping (`Observations`,
    e.g. `tesseract_mb.estimators.streaming.group_split` of a log streamed in chunks; the
    methods must then be grouped ones, ``Estimator.grouped``).

    ``holdout`` is the fraction the split was made with (reported); ``rng`` drives the fits
    as `heldout_report`'s does (the same stream per method).
    """
    f = "score_heldout"
    _check_methods(methods, options, f)
    for name, part in (("train", train), ("test", test)):
        if part.n_samples == 0:
            raise ValueError(f"The {name!r} parameter of {f} holds no transitions.")
    _, *streams = as_generator(rng).spawn(2 + len(ESTIMATORS))
    return _score(
        train, test, methods, holdout, reward_rank, transition_rank, options, n_jobs, streams
    )


def _score(
    train: Dataset | Observations,
    test: Dataset | Observations,
    methods: Sequence[str],
    holdout: float,
    reward_rank: int | str | None,
    transition_rank: int | str | None,
    options: Mapping[str, Mapping[str, Any]] | None,
    n_jobs: int,
    streams: Sequence[np.random.Generator],
) -> HeldoutReport:
    """Fit every method and the baseline on ``train`` (one stream each), score on ``test``."""
    options = options or {}
    scored = []
    warned: list[tuple[str, str]] = []
    for label in [*dict.fromkeys(methods), BASELINE]:
        opts: dict[str, Any]
        if label == BASELINE:
            name, fit_rng, opts = BASELINE_METHOD, streams[-1], dict(BASELINE_OPTIONS)
        else:
            name, fit_rng = label, streams[list(ESTIMATORS).index(label)]
            opts = dict(options.get(name, {}))
        if label == BASELINE and isinstance(train, Observations) and isinstance(test, Observations):
            metrics, seconds = _grouped_baseline(train, test)
            scored.append(replace(metrics, fit_seconds=seconds))
            continue
        start = time.perf_counter()
        # Fallback states and unconverged refits are this method's answer on this split:
        # reported in the report (fit_warnings), not shown.
        with _parallel.collect(InsufficientDataWarning, ConvergenceWarning) as caught:
            model = fit_model(
                name,
                train,
                reward_rank=reward_rank,
                transition_rank=transition_rank,
                n_jobs=n_jobs,
                rng=fit_rng,
                **opts,
            )
        seconds = time.perf_counter() - start
        scored.append(replace(heldout_metrics(model, test, method=label), fit_seconds=seconds))
        warned.extend((label, message) for message in caught)
    return HeldoutReport(tuple(scored), train.n_samples, test.n_samples, holdout, tuple(warned))
