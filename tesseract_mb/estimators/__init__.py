"""Estimators of R(s) and P(s) from samples, one module per algorithm.

- `.observations`: samples grouped per state and joint action (the input of all).
- `.tabular`: the baseline that ignores tensor structure.
- `.als`: CP-ALS on observed entries, with a validated ridge.
- `.rtpm`: whitening + robust tensor power method on the moment tensors.
- `.mom`: median-of-means selection rules.
- `.convex`: Square Deal, the convex reference (nuclear norm of the square unfolding).
- `.model`: `estimate_model`, R-hat and P-hat for every state.
- `.errors`: Frobenius errors against the truth, computed in CP / sparse form.
"""

from __future__ import annotations

from ..exceptions import ConvergenceWarning, InsufficientDataWarning
from ..sparse import SparseTensor
from .als import CPFit, CVFit, fit_cp_als, fit_cp_als_cv
from .convex import (
    ConvexCVFit,
    ConvexFit,
    SquareDealModel,
    estimate_square_deal,
    fit_square_deal,
    fit_square_deal_cv,
)
from .errors import ModelErrors, ModelEstimate, model_errors
from .model import CPModel, ModelDiagnostics, degrees_of_freedom, estimate_model
from .mom import MoMSelection, select_median_of_means
from .observations import Observations, StateObservations, group_observations
from .rtpm import RTPMFit, RTPMResult, moment_entries, symmetric_rtpm, whitened_rtpm
from .tabular import TabularModel, fit_tabular

__all__ = [
    "CPFit",
    "ConvexCVFit",
    "ConvexFit",
    "CPModel",
    "CVFit",
    "ConvergenceWarning",
    "InsufficientDataWarning",
    "ModelDiagnostics",
    "ModelErrors",
    "ModelEstimate",
    "MoMSelection",
    "Observations",
    "RTPMFit",
    "RTPMResult",
    "SparseTensor",
    "SquareDealModel",
    "StateObservations",
    "TabularModel",
    "degrees_of_freedom",
    "estimate_model",
    "estimate_square_deal",
    "fit_cp_als",
    "fit_cp_als_cv",
    "fit_square_deal",
    "fit_square_deal_cv",
    "fit_tabular",
    "group_observations",
    "model_errors",
    "moment_entries",
    "select_median_of_means",
    "symmetric_rtpm",
    "whitened_rtpm",
]
