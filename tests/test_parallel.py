"""Threads: `thread_map` gives the results and warnings of a sequential run; fits on threads
are the fits of one thread."""

from __future__ import annotations

import threading
import warnings

import numpy as np
import pytest

from tesseract_mb import generate_mmdp, sample_transitions, uniform_policy
from tesseract_mb._parallel import available_cores, suppress, thread_map, warn
from tesseract_mb.cli import main
from tesseract_mb.estimators.als import ConvergenceWarning
from tesseract_mb.estimators.model import InsufficientDataWarning, estimate_model
from tesseract_mb.estimators.registry import fit_model


class _Note(UserWarning):
    pass


def _noisy(x: int) -> int:
    warn(f"item {x}", _Note)
    if x % 2:
        warn(f"odd {x}", ConvergenceWarning)
    return x * x


def test_thread_map_keeps_results_and_warnings_in_item_order() -> None:
    items = list(range(7))
    with warnings.catch_warnings(record=True) as seq:
        warnings.simplefilter("always")
        expected = thread_map(_noisy, items, 1)
    with warnings.catch_warnings(record=True) as par:
        warnings.simplefilter("always")
        got = thread_map(_noisy, items, 3, costs=[1, 5, 2, 7, 0, 3, 3])
    assert got == expected == [x * x for x in items]
    assert [str(w.message) for w in par] == [str(w.message) for w in seq]
    assert [w.category for w in par] == [w.category for w in seq]
    # Re-emitted on the calling thread: they point at this file, not concurrent.futures.
    assert {w.filename for w in par} == {__file__}


def test_thread_map_runs_on_several_threads_and_costliest_first() -> None:
    started: list[int] = []
    names: set[str] = set()
    lock = threading.Lock()
    barrier = threading.Barrier(2, timeout=10)

    def func(x: int) -> int:
        with lock:
            started.append(x)
            names.add(threading.current_thread().name)
        if x in (3, 1):  # the two costliest meet: both threads are busy at once
            barrier.wait()
        return x

    assert thread_map(func, [0, 1, 2, 3], 2, costs=[0, 5, 1, 9]) == [0, 1, 2, 3]
    assert started[:2] in ([3, 1], [1, 3])
    assert len(names) == 2


def test_suppress_reaches_the_workers_and_not_other_categories() -> None:
    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        with suppress(_Note):
            thread_map(_noisy, [0, 1, 2], 2)
        thread_map(_noisy, [5], 2)
    assert [str(w.message) for w in rec] == ["odd 1", "item 5", "odd 5"]


def test_thread_map_raises_the_first_error_after_the_earlier_warnings() -> None:
    def func(x: int) -> int:
        warn(f"before {x}", _Note)
        if x >= 2:
            raise ValueError(f"bad {x}")
        return x

    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        with pytest.raises(ValueError, match="bad 2"):
            thread_map(func, [0, 1, 2, 3], 2)
    assert [str(w.message) for w in rec] == ["before 0", "before 1", "before 2"]


def test_available_cores_is_positive() -> None:
    assert available_cores() >= 1


def _same(a, b) -> None:
    for ta, tb in zip((*a.rewards, *a.transitions), (*b.rewards, *b.transitions), strict=True):
        np.testing.assert_array_equal(ta.weights, tb.weights)
        for fa, fb in zip(ta.factors, tb.factors, strict=True):
            np.testing.assert_array_equal(fa, fb)


@pytest.mark.parametrize(
    ("method", "ranks"),
    [("als", (2, 2)), ("als", ("auto", "auto")), ("als-mom", (2, 2)), ("rtpm", (2, 2))],
)
def test_estimate_model_is_the_same_on_one_or_several_threads(method, ranks) -> None:
    m = generate_mmdp(3, 4, 4, rng=0)
    data = sample_transitions(m, uniform_policy(4, 3, 4), 3000, rng=1)
    kw = dict(reward_rank=ranks[0], transition_rank=ranks[1], method=method, rng=2)
    with warnings.catch_warnings(record=True) as seq:
        warnings.simplefilter("always")
        one = estimate_model(data, n_jobs=1, **kw)
    with warnings.catch_warnings(record=True) as par:
        warnings.simplefilter("always")
        three = estimate_model(data, n_jobs=3, **kw)
    _same(one, three)
    np.testing.assert_array_equal(one.diagnostics.reward_ridges, three.diagnostics.reward_ridges)
    assert [str(w.message) for w in par] == [str(w.message) for w in seq]


def test_fallback_warnings_survive_threads_and_point_at_the_caller() -> None:
    m = generate_mmdp(3, 6, 3, rng=0)
    data = sample_transitions(m, uniform_policy(3, 3, 6), 60, rng=1)  # too few for rank 3
    # RTPM's states are fitted on the workers, and it warns there (states it cannot fit).
    with pytest.warns(InsufficientDataWarning, match="Whitened RTPM could not fit") as rec:
        fit_model("rtpm", data, reward_rank=3, transition_rank=3, n_jobs=2, rng=0)
    ours = [w for w in rec if w.category is InsufficientDataWarning]
    assert len(ours) >= 2
    assert {w.filename for w in ours} == {__file__}
    # ALS warns while planning its tasks, on the calling thread: the same place.
    with pytest.warns(InsufficientDataWarning) as rec:
        fit_model("als", data, reward_rank=3, transition_rank=3, n_jobs=2, rng=0)
    assert {w.filename for w in rec if w.category is InsufficientDataWarning} == {__file__}


def test_n_jobs_is_checked() -> None:
    m = generate_mmdp(2, 3, 2, rng=0)
    data = sample_transitions(m, uniform_policy(2, 2, 3), 200, rng=1)
    with pytest.raises(ValueError, match="'n_jobs' parameter of estimate_model"):
        estimate_model(data, reward_rank=1, transition_rank=2, n_jobs=0)
    with pytest.raises(ValueError, match="'n_jobs' parameter of fit_model"):
        fit_model("als", data, reward_rank=1, transition_rank=2, n_jobs=10**6)


def test_cli_jobs_gives_the_same_numbers(capsys) -> None:
    import json

    base = ["estimate", "--agents", "3", "--actions", "4", "--samples", "3000", "--json"]
    outs = []
    for jobs in ("1", "2"):
        assert main([*base, "--method", "als,rtpm", "--jobs", jobs, "--quiet"]) == 0
        rows = json.loads(capsys.readouterr().out)["results"]
        outs.append([(r["method"], r["reward_relative"], r["transition_relative"]) for r in rows])
    assert outs[0] == outs[1]
    for bad in ("0", "5000"):
        with pytest.raises(SystemExit) as exc:
            main([*base, "--jobs", bad])
        assert exc.value.code == 2
        assert "argument --jobs" in capsys.readouterr().err


def test_collect_keeps_the_messages_instead_of_showing_them_also_from_workers() -> None:
    from tesseract_mb._parallel import collect

    with warnings.catch_warnings(record=True) as rec:
        warnings.simplefilter("always")
        with collect(ConvergenceWarning) as caught:
            thread_map(_noisy, [1, 2, 3], 2)
    assert caught == ["odd 1", "odd 3"]
    assert [str(w.message) for w in rec] == ["item 1", "item 2", "item 3"]


def test_run_tesseract_reports_its_fit_warnings_in_the_result() -> None:
    from tesseract_mb import run_tesseract, tensor_game

    game = tensor_game(3, 6, 3, rng=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error", InsufficientDataWarning)  # none may be shown
        res = run_tesseract(
            game, n_episodes=2, episode_length=1, n_chains=20, reward_rank=3,
            transition_rank=1, reward_noise="none", rng=0,
        )  # fmt: skip
    assert res.fit_warnings, "20 samples of 216 joint actions cannot fit rank 3"
    assert all(ep in (0, 1) for ep, _ in res.fit_warnings)
    assert any("fewer than the degrees of freedom" in m for _, m in res.fit_warnings)


def test_heldout_report_reports_its_fit_warnings() -> None:
    from tesseract_mb.estimators.heldout import heldout_report

    m = generate_mmdp(3, 6, 3, rng=0)
    data = sample_transitions(m, uniform_policy(3, 3, 6), 80, rng=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error", InsufficientDataWarning)  # none may be shown
        rep = heldout_report(data, ["als"], reward_rank=3, transition_rank=3, rng=0)
    assert rep.fit_warnings
    assert {method for method, _ in rep.fit_warnings} == {"als"}


def test_fit_and_judge_is_fit_model_then_model_errors_with_warnings_reported() -> None:
    from tesseract_mb.estimators.errors import model_errors
    from tesseract_mb.estimators.judge import fit_and_judge

    m = generate_mmdp(3, 6, 3, rng=0)
    data = sample_transitions(m, uniform_policy(3, 3, 6), 80, rng=1)
    with warnings.catch_warnings():
        warnings.simplefilter("error", InsufficientDataWarning)  # reported, not shown
        judged = fit_and_judge("als", data, m, reward_rank=3, transition_rank=3, rng=4)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", InsufficientDataWarning)
        direct = fit_model("als", data, reward_rank=3, transition_rank=3, rng=4)
    _same(judged.model, direct)
    assert judged.errors.summary() == model_errors(m, direct).summary()
    assert judged.fit_warnings
    assert judged.seconds > 0
    with pytest.raises(ValueError, match="'truth' parameter of fit_and_judge"):
        fit_and_judge("als", data, direct, reward_rank=3, transition_rank=3)
