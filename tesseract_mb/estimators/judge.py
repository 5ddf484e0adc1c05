"""Fit, then judge against the truth: the last two steps of generate -> sample -> fit -> report.

The command line's ``estimate`` and the sample-vs-error experiment both fit a registered
method to samples of a known MMDP and measure the fit's errors against it; `fit_and_judge`
is that step, once. The fit's fallback and convergence warnings are reported in the result
(a fitted state that fell back, a refit stopped at its iteration cap are the method's
answer, measured all the same) instead of being shown or silenced.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from .. import _parallel
from .._validation import MAX_RANK, NONE, SEED, Checked, Instance, Int, Options, validate_params
from ..exceptions import ConvergenceWarning, InsufficientDataWarning
from ..mmdp import MMDP
from ..protocols import Model
from ..sampling import Dataset
from .errors import ModelErrors, model_errors
from .model import MAX_JOBS
from .registry import fit_model

__all__ = ["JudgedFit", "fit_and_judge"]


@dataclass(frozen=True)
class JudgedFit:
    """Result of `fit_and_judge`.

    Attributes
    ----------
    model : Model
        The fitted model.
    errors : ModelErrors
        Its errors against the truth (`model_errors`).
    seconds : float
        Wall time of the fit and the error evaluation.
    fit_warnings : tuple of str
        Messages of the fit's `InsufficientDataWarning` and `ConvergenceWarning`.
    """

    model: Model
    errors: ModelErrors
    seconds: float
    fit_warnings: tuple[str, ...]


@validate_params(
    method=Checked("a registered estimator's name (ESTIMATORS)"),
    data=Instance(Dataset, "a Dataset"),
    truth=Instance(MMDP, "the true MMDP"),
    reward_rank=(Int(1, MAX_RANK), Options(("auto",)), NONE),
    transition_rank=(Int(1, MAX_RANK), Options(("auto",)), NONE),
    n_jobs=Int(1, MAX_JOBS),
    rng=SEED,
    options=Checked("the method's own options (ESTIMATORS[method].options)"),
)
def fit_and_judge(
    method: str,
    data: Dataset,
    truth: MMDP,
    *,
    reward_rank: int | str | None,
    transition_rank: int | str | None,
    n_jobs: int = 1,
    rng: int | np.random.Generator | None = None,
    **options: Any,
) -> JudgedFit:
    """`fit_model` with ``method`` on ``data``, then `model_errors` against ``truth``.

    Parameters are those of `fit_model` (``options`` are the method's own), and ``truth``
    the MMDP the data were drawn from.

    Returns
    -------
    JudgedFit
    """
    start = time.perf_counter()
    with _parallel.collect(InsufficientDataWarning, ConvergenceWarning) as caught:
        model = fit_model(
            method,
            data,
            reward_rank=reward_rank,
            transition_rank=transition_rank,
            n_jobs=n_jobs,
            rng=rng,
            **options,
        )
    errors = model_errors(truth, model)
    return JudgedFit(model, errors, time.perf_counter() - start, tuple(caught))
