"""Estimators of R(s) and P(s) from samples: the tabular baseline and error measures.

Each estimator is a function ``fit_*(dataset, ...)`` returning per-state tensors; errors
against the truth come from :func:`model_errors`, computed in CP / sparse form.
"""

from __future__ import annotations

from ..sparse import SparseTensor
from .errors import ModelErrors, ModelEstimate, model_errors
from .tabular import TabularModel, fit_tabular

__all__ = [
    "ModelErrors",
    "ModelEstimate",
    "SparseTensor",
    "TabularModel",
    "fit_tabular",
    "model_errors",
]
