"""Parameter constraints declared as data (tesseract_mb/_validation.py, issue 15 item 1)."""

from __future__ import annotations

import inspect
import math
import warnings

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

import tesseract_mb as tm
from tesseract_mb._validation import (
    NONE,
    SEED,
    Checked,
    Flag,
    Int,
    InvalidParameterError,
    Options,
    Real,
    check_param,
    user_stacklevel,
    validate_params,
)

#: Public functions without declared constraints, and why (none left: every entry of
#: tesseract_mb.__all__ that is a function declares every parameter).
UNDECLARED: dict[str, str] = {}


def _public_functions() -> list[str]:
    return [n for n in tm.__all__ if inspect.isfunction(getattr(tm, n))]


@pytest.mark.parametrize("name", _public_functions())
def test_every_public_function_declares_every_parameter(name: str) -> None:
    fn = getattr(tm, name)
    if name in UNDECLARED:
        pytest.skip(UNDECLARED[name])
    declared = getattr(fn, "__parameter_constraints__", None)
    assert declared is not None, f"{name} has no @validate_params declaration"
    params = set(inspect.signature(fn).parameters)
    assert set(declared) == params


def test_one_message_template_names_function_parameter_allowed_and_given() -> None:
    with pytest.raises(InvalidParameterError) as err:
        tm.generate_mmdp(0, 3, 2)
    assert str(err.value) == (
        "The 'n_agents' parameter of generate_mmdp must be an int in [1, 10000]. Got 0 instead."
    )
    # a wrong type and a wrong value are the same mistake: both except clauses catch it
    assert isinstance(err.value, ValueError)
    assert isinstance(err.value, TypeError)
    with pytest.raises(TypeError, match=r"'reward_rank' .* an int in \[1, 1000\] or one of 'auto'"):
        tm.estimate_model(
            tm.Dataset.from_arrays(
                states=[0], actions=[[0]], rewards=[0.0], next_states=[0], n_actions=[2]
            ),
            reward_rank="two",
            transition_rank=2,
        )


def test_a_long_value_is_shown_by_its_type() -> None:
    with pytest.raises(TypeError, match="Got an array of shape \\(3,\\) and dtype int64 instead"):
        tm.generate_mmdp(np.arange(3), 3, 2)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="Got a dict instead"):
        tm.save_dataset({"states": np.arange(10**4)}, "x.npz")  # type: ignore[arg-type]


def test_converted_values_reach_the_body() -> None:
    seen = {}

    @validate_params(n=Int(1), x=Real(0.0), flag=Flag(), rng=SEED)
    def f(n, x, flag, rng=None):  # type: ignore[no-untyped-def]
        seen.update(n=n, x=x, flag=flag)

    f(np.int32(3), np.float32(0.5), np.bool_(True))
    assert (type(seen["n"]), type(seen["x"]), seen["flag"]) == (int, float, True)
    with pytest.raises(TypeError, match="'flag' parameter of f must be a bool. Got 1 instead"):
        f(1, 1.0, 1)  # an int where a bool belongs: a swapped argument, refused
    with pytest.raises(TypeError, match="'rng'"):
        f(1, 1.0, True, rng=-1)
    with pytest.raises(TypeError, match="^f: missing a required argument: 'x'$"):
        f(1)


def test_an_undeclared_parameter_is_a_package_error_at_import() -> None:
    with pytest.raises(AssertionError, match=r"undeclared \['b'\], unknown \['c'\]"):

        @validate_params(a=Int(), c=Int())
        def g(a, b):  # type: ignore[no-untyped-def]
            return a, b


@given(
    value=st.one_of(
        st.integers(-(2**70), 2**70),
        st.floats(allow_nan=True, allow_infinity=True),
        st.booleans(),
        st.none(),
        st.text(max_size=5),
    ),
    low=st.one_of(st.none(), st.integers(-5, 5)),
    span=st.one_of(st.none(), st.integers(0, 10)),
)
def test_int_accepts_exactly_the_integers_in_range(
    value: object, low: int | None, span: int | None
) -> None:
    high = None if span is None or low is None else low + span
    c = Int(low, high)
    ok = (
        isinstance(value, int)
        and not isinstance(value, bool)
        and (low is None or value >= low)
        and (high is None or value <= high)
    )
    if ok:
        assert check_param(value, "k", c, "f") == value
    else:
        with pytest.raises(InvalidParameterError, match="'k' parameter of f must be an int"):
            check_param(value, "k", c, "f")


@given(
    value=st.one_of(st.floats(allow_nan=True, allow_infinity=True), st.integers(-10, 10)),
    low_open=st.booleans(),
    high_open=st.booleans(),
)
def test_real_accepts_exactly_the_finite_values_in_the_interval(
    value: float, low_open: bool, high_open: bool
) -> None:
    c = Real(-1.0, 1.0, low_open=low_open, high_open=high_open)
    v = float(value)
    ok = (
        math.isfinite(v)
        and (v > -1.0 if low_open else v >= -1.0)
        and (v < 1.0 if high_open else v <= 1.0)
    )
    if ok:
        assert check_param(value, "x", c, "f") == v
    else:
        with pytest.raises(InvalidParameterError, match="a finite float in"):
            check_param(value, "x", c, "f")


def test_alternatives_options_none_and_checked() -> None:
    allowed = (Int(1), Options(("auto",)), NONE)
    assert check_param("auto", "r", allowed, "f") == "auto"
    assert check_param(None, "r", allowed, "f") is None
    with pytest.raises(
        InvalidParameterError,
        match=r"must be an int in \[1, inf\), one of 'auto' or None. Got 'Auto' instead",
    ):
        check_param("Auto", "r", allowed, "f")
    marker = object()
    assert check_param(marker, "m", Checked("anything the body checks"), "f") is marker


def test_bounds_refuse_values_that_would_hang() -> None:
    m = tm.tensor_game(3, 3, 2, rng=0)
    with pytest.raises(ValueError, match=r"'rank' parameter of bellman_iteration .* 1000000\]"):
        tm.bellman_iteration(m, tm.uniform_policy(1, 3, 3), 10**20, gamma=0.0)
    with pytest.raises(ValueError, match="'n_restarts' parameter of greedy_actions"):
        tm.greedy_actions(tm.evaluate_policy(m, tm.uniform_policy(1, 3, 3)).q, n_restarts=10**9)
    with pytest.raises(ValueError, match=r"environment steps, .* at most 1e\+08"):
        tm.run_tesseract(m, n_episodes=10**4, episode_length=10**3, n_chains=100)
    with pytest.raises(ValueError, match=r"'n_agents' parameter of tensor_game .* 10000\]"):
        tm.tensor_game(10**9, 10, 2)
    with pytest.raises(ValueError, match=r"10\^200 joint actions"):
        tm.tensor_game(200, 10, 2)  # the dense reward would need 10^200 entries
    with pytest.raises(ValueError, match=r"'n_episodes' parameter of run_tesseract .* 10000\]"):
        tm.run_tesseract(m, n_episodes=10**5, episode_length=1, n_chains=1)
    with pytest.raises(ValueError, match=r"'n_iter' parameter of bellman_iteration .* 10000\]"):
        tm.bellman_iteration(m, tm.uniform_policy(1, 3, 3), 2, n_iter=10**6)
    with pytest.raises(ValueError, match=r"'burn_in' \(100\) steps of n_chains=1000000 chains"):
        tm.sample_transitions(m, tm.uniform_policy(1, 3, 3), 50, n_chains=10**6)


def test_warnings_point_at_the_callers_line() -> None:
    def warn() -> None:
        warnings.warn("x", UserWarning, stacklevel=user_stacklevel())

    with warnings.catch_warnings(record=True) as record:
        warnings.simplefilter("always")
        warn()  # outside the package: the function's own frame is the user's
    assert record[0].filename == __file__


def test_a_model_argument_is_checked_without_building_its_cp_form() -> None:
    # isinstance with the runtime Model protocol would evaluate every property: a tabular
    # model's `rewards` is its CP form, built on first access (Algorithm 1 passes its previous
    # fit as `init` every episode).
    from tesseract_mb._validation import Implements
    from tesseract_mb.estimators.registry import fit_model
    from tesseract_mb.protocols import Model

    m = tm.generate_mmdp(2, 3, 2, rng=0)
    data = tm.sample_transitions(m, tm.uniform_policy(2, 2, 3), 500, rng=1)
    tab = fit_model("tabular", data)
    assert check_param(tab, "init", Implements(Model, "a Model"), "f") is tab
    assert "rewards" not in tab.__dict__  # the cached CP form was not built
    assert check_param(m, "init", Implements(Model, "a Model"), "f") is m
    with pytest.raises(ValueError, match="The 'init' parameter of fit_model must be"):
        fit_model("tabular", data, init=data)  # a Dataset is no Model
