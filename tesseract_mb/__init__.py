"""tesseract-mb: model-based multi-agent RL with low-rank (CP) tensors.

Model-based Tesseract (Mahajan et al., ICML 2021): finite MMDPs whose reward and transition
tensors have low CP rank, a vectorised sampler, estimators of R and P from samples, and the
tools to check the paper's theorems. The pipeline, in the order data flows:
`cp` (CP algebra), `protocols` (the `Model` every stage exchanges), `mmdp` (model and
generators), `dense` (dense models from other toolkits), `policies`, `sampling`, `logs`
(logged transitions from CSV / Parquet),
`estimators` (with their registry, held-out report and model files), `planning` (the CP
Bellman planner),
`algorithm` (Algorithm 1), `theory` (the bounds of
Section 4 and what they limit), `scaling` (Theorem 2's sample scaling),
`checks` (the theorems tried on many instances), `cli`.
"""

from __future__ import annotations

from ._io import package_version
from .algorithm import TesseractResult, run_tesseract
from .checks import CheckReport, run_check
from .estimators import (
    CPModel,
    ModelErrors,
    SparseTensor,
    TabularModel,
    estimate_model,
    fit_tabular,
    model_errors,
)
from .estimators.files import load_model, save_model
from .estimators.heldout import heldout_report, score_heldout
from .estimators.registry import ESTIMATORS, fit_model
from .exceptions import DenseSizeError
from .logs import read_transitions, write_transitions
from .mmdp import MMDP, generate_mmdp, import_dense, load_mmdp, save_mmdp, tensor_game
from .planning import (
    bellman_iteration,
    bellman_operator,
    evaluate_policy,
    greedy_actions,
    improve_policy,
    policy_iteration,
    project_rank,
)
from .policies import (
    check_policy,
    deterministic_policy,
    expected_rewards,
    joint_probability,
    random_policy,
    state_transition_matrix,
    stationary_distribution,
    uniform_policy,
)
from .protocols import Model
from .sampling import Dataset, load_dataset, sample_transitions, save_dataset
from .scaling import samples_to_accuracy, scaling_sweep
from .theory import (
    evaluation_error,
    lemma1_bound,
    rank_certificate,
    theorem1_bound,
    theorem2_terms,
    theorem3_bound,
    transition_tv,
)

__version__ = package_version()

__all__ = [
    "CPModel",
    "CheckReport",
    "Dataset",
    "DenseSizeError",
    "ESTIMATORS",
    "MMDP",
    "Model",
    "ModelErrors",
    "SparseTensor",
    "TabularModel",
    "TesseractResult",
    "__version__",
    "bellman_iteration",
    "bellman_operator",
    "check_policy",
    "deterministic_policy",
    "estimate_model",
    "evaluate_policy",
    "evaluation_error",
    "expected_rewards",
    "fit_model",
    "fit_tabular",
    "generate_mmdp",
    "greedy_actions",
    "heldout_report",
    "import_dense",
    "improve_policy",
    "joint_probability",
    "lemma1_bound",
    "load_dataset",
    "load_mmdp",
    "load_model",
    "model_errors",
    "policy_iteration",
    "project_rank",
    "random_policy",
    "rank_certificate",
    "read_transitions",
    "run_check",
    "run_tesseract",
    "sample_transitions",
    "samples_to_accuracy",
    "save_dataset",
    "save_mmdp",
    "score_heldout",
    "save_model",
    "scaling_sweep",
    "state_transition_matrix",
    "stationary_distribution",
    "tensor_game",
    "theorem1_bound",
    "theorem2_terms",
    "theorem3_bound",
    "transition_tv",
    "uniform_policy",
    "write_transitions",
]
