"""The theory-check runners: they pass with the paper's bounds and catch deliberately wrong ones.

Every check is fed a bound that is wrong in a plausible way (a forgotten factor) and must
report a violation with the seed that reproduces it; the same grid with the paper's bound
must report none. The CLI must exit 1 on a violation and 0 otherwise.
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from tesseract_mb import checks
from tesseract_mb.checks import CHECK_NAMES, AxisSweep, SweepGrid, run_check
from tesseract_mb.checks import instances as check_instances
from tesseract_mb.checks import runners as check_runners
from tesseract_mb.cli import main
from tesseract_mb.theory import lemma1_bound

# Independent transitions with k2 = 3 and |S| = 4 give Q^pi(s) more than k1 + k2 components,
# and a 9 x 9 square unfolding (n = 4, |U| = 3) can show it.
THEOREM1_GRID = {"agents": (4,), "actions": (3,), "states": (4,)}


def test_theorem1_holds_and_misses_nothing_on_its_grid() -> None:
    rep = run_check("theorem1", instances=4, **THEOREM1_GRID)
    assert rep.passed, rep.summary()
    assert rep.instances == 8  # two structures x 4 seeds
    for row in rep.rows:
        assert row.extra["certificate_error_max"] <= 1e-10
        assert 0 < max(row.tightness) <= 1


def test_theorem1_without_the_states_factor_is_caught_on_independent_transitions() -> None:
    """k1 + k2 instead of k1 + k2 |S|: wrong for the independent structure."""
    rep = run_check(
        "theorem1",
        instances=6,
        bound=lambda m: m.reward_rank + m.transition_rank,
        **THEOREM1_GRID,
    )
    by_structure = {r.config["structure"]: r for r in rep.rows}
    independent = by_structure["independent"]
    assert independent.violations >= 1, independent.summary()
    assert max(independent.tightness) > 1
    cfg, seed = rep.first_violation()
    # The reported seed reproduces the violation on its own.
    again = run_check(
        "theorem1",
        instances=1,
        seed=seed,
        bound=lambda m: m.reward_rank + m.transition_rank,
        **{k: (cfg[k],) for k in ("agents", "actions", "states")},
    )
    assert {r.config["structure"]: r.violations for r in again.rows}[cfg["structure"]] == 1


def test_corollary1_holds_at_sufficient_rank_and_fails_at_rank_one() -> None:
    grid = {"agents": (2,), "actions": (3,), "states": (3,)}
    assert run_check("corollary1", instances=3, n_iter=8, **grid).passed
    wrong = run_check("corollary1", instances=3, n_iter=8, bound=lambda m: 1, **grid)
    assert wrong.violations >= 1, wrong.summary()


def test_lemma1_without_the_states_factor_is_caught() -> None:
    grid = {"agents": (2,), "actions": (3,), "states": (3,), "estimators": ("rtpm", "tabular")}
    assert run_check("lemma1", instances=2, **grid).passed
    wrong = run_check("lemma1", instances=2, bound=lambda tv: lemma1_bound(tv.f, tv.eps, 1), **grid)
    assert wrong.violations >= 1, wrong.summary()


def test_theorem3_with_the_first_term_and_the_horizon_dropped_is_caught() -> None:
    """eps alone (no transition term, no 1/(1 - gamma)) is wrong; the check must say so.

    Dropping the first term alone was never violated on these instance families (0 of 216):
    eps is a Frobenius norm over |U|^n entries, much larger than the entry-wise errors that
    drive sup |Q - Q-hat|, so the paper's bound is loose (median tightness about 0.01).
    """
    grid = {"agents": (1, 2, 3), "actions": (3,), "states": (3,), "estimators": ("als",)}
    assert run_check("theorem3", instances=2, **grid).passed
    wrong = run_check("theorem3", instances=2, bound=lambda ev: ev.eps, **grid)
    assert wrong.violations >= 1, wrong.summary()


def test_theorem2_with_a_zero_exponent_is_caught(monkeypatch: pytest.MonkeyPatch) -> None:
    """Claiming that the samples needed do not grow with |U| at all must be a violation."""
    monkeypatch.setitem(
        checks.THEOREM2_SWEEPS, "quick", SweepGrid((AxisSweep("actions", (3, 6), 3),), seeds=1)
    )
    right = run_check("theorem2", quick=True)
    assert right.passed, right.summary()
    wrong = run_check("theorem2", quick=True, bound=lambda sweep: -1.0, exponent_tol=0.0)
    assert wrong.violations == 1, wrong.summary()
    assert wrong.sweeps[0].exponents["als"] is not None


def test_instances_are_reproducible_from_their_seed() -> None:
    grid = {"agents": (2,), "actions": (2,), "states": (3,)}
    many = run_check("theorem1", instances=4, seed=10, **grid)
    one = run_check("theorem1", instances=1, seed=12, **grid)
    for a, b in zip(many.rows, one.rows, strict=True):
        assert a.seeds[2] == b.seeds[0] == 12
        assert a.tightness[2] == b.tightness[0]


def test_cli_check_exits_one_on_a_violation_and_names_the_seed(
    monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["check", "theorem1", "--instances", "3", "--agents", "4", "--actions", "3"]
    args += ["--states", "4"]
    assert main(args) == 0
    monkeypatch.setattr(
        check_runners, "_default_bound", lambda name: lambda m: m.reward_rank + m.transition_rank
    )
    capsys.readouterr()
    assert main(args) == 1
    out = capsys.readouterr().out
    assert "VIOLATION at seed" in out
    assert main([*args, "--json"]) == 1
    doc = json.loads(capsys.readouterr().out)
    assert doc["passed"] is False
    (rep,) = doc["checks"]
    assert rep["violations"] >= 1
    assert any(row["violating_seeds"] for row in rep["rows"])


def test_cli_check_json_lists_every_check(capsys: pytest.CaptureFixture[str]) -> None:
    assert (
        main(
            ["check", "corollary1", "--quick", "--agents", "2", "--actions", "2", "--json"]
            + ["--states", "2", "--instances", "1", "--iterations", "3"]
        )
        == 0
    )
    doc = json.loads(capsys.readouterr().out)
    assert [c["check"] for c in doc["checks"]] == ["corollary1"]
    row = doc["checks"][0]["rows"][0]
    assert row["instances"] == 1
    assert row["violations"] == 0
    assert 0 < row["tightness_max"] <= 1


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"name": "theorem4"}, "'name'"),
        ({"name": "theorem1", "instances": 0}, "'instances'"),
        ({"name": "theorem1", "agents": (0,)}, "'agents'"),
        ({"name": "lemma1", "estimators": ("magic",)}, "'estimators'"),
        ({"name": "theorem1", "seed": -1}, "'seed'"),
    ],
)
def test_bad_input_names_the_parameter(kwargs: dict, message: str) -> None:
    name = kwargs.pop("name")
    with pytest.raises(ValueError, match=message):
        run_check(name, **kwargs)


def test_cli_bad_input_exits_two(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as exc:
        main(["check", "theorem9"])
    assert exc.value.code == 2
    assert "Traceback" not in capsys.readouterr().err


def test_every_check_has_a_script() -> None:
    from pathlib import Path

    root = Path(__file__).resolve().parents[1] / "theory_checks"
    for name in CHECK_NAMES:
        text = (root / f"{name}.py").read_text()
        assert f'"check", "{name}"' in text


def test_vacuous_instances_are_flagged_not_passed() -> None:
    """RTPM rows summing to <= 0 with eps |S| >= 1: Lemma 1 says nothing there."""
    rep = run_check(
        "lemma1",
        instances=2,
        agents=(2,),
        actions=(3,),
        states=(3,),
        estimators=("rtpm",),
    )
    (row,) = [r for r in rep.rows if r.config["structure"] == "independent"]
    assert row.extra["vacuous"] == 1, row.summary()
    assert row.violations == 0
    assert sum(np.isnan(row.tightness)) == 1
    assert any("instance(s) had a row of P-hat" in note for note in rep.notes)


def test_theorem2_counts_a_size_never_reached_as_a_violation(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """Leaving a censored size out of the fit would bias the exponent down."""
    import dataclasses

    real = check_runners.scaling_sweep

    def censored(*args: object, **kwargs: object) -> object:
        sw = real(*args, **kwargs)
        pts = list(sw.points["als"])
        pts[-1] = dataclasses.replace(pts[-1], needed=None)
        return dataclasses.replace(sw, points={**sw.points, "als": tuple(pts)})

    monkeypatch.setitem(
        checks.THEOREM2_SWEEPS, "quick", SweepGrid((AxisSweep("actions", (3, 4, 6), 3),), seeds=1)
    )
    assert run_check("theorem2", quick=True).passed
    monkeypatch.setattr(check_runners, "scaling_sweep", censored)
    rep = run_check("theorem2", quick=True)
    assert rep.violations == 1, rep.summary()


def test_cli_check_refuses_flags_the_check_does_not_use(
    capsys: pytest.CaptureFixture[str],
) -> None:
    assert main(["check", "theorem1", "--estimators", "als"]) == 2
    assert "--estimators" in capsys.readouterr().err
    assert main(["check", "theorem2", "--agents", "3"]) == 2
    assert main(["check", "lemma1", "--iterations", "3"]) == 2


@pytest.mark.parametrize(
    ("name", "kwargs", "pattern"),
    [
        ("theorem1", {"instances": 101}, r"'instances' parameter of run_check .*\[1, 100\]"),
        ("theorem2", {"instances": 101}, r"'instances' parameter of run_check .*\[1, 100\]"),
        ("corollary1", {"n_iter": 501}, r"'n_iter' parameter of run_check .*\[1, 500\]"),
        ("theorem1", {"agents": [65]}, r"'agents' parameter of run_check .*\[1, 64\]"),
        ("theorem1", {"agents": [2**62]}, r"'agents' parameter of run_check"),
        ("lemma1", {"agents": [20], "actions": [3]}, r"dense model of .* at most 1e\+06"),
        ("theorem1", {"agents": [17], "actions": [1]}, r"2\^16 - 1 unfoldings"),
        (
            "lemma1",
            {"agents": [1, 2, 3, 4], "actions": [2, 3], "states": [2, 3, 4], "instances": 100},
            r"make 14400 instances; at most 10000 are run",
        ),
    ],
)
def test_run_check_refuses_what_would_exhaust_memory_or_time_before_any_work(
    monkeypatch: pytest.MonkeyPatch, name: str, kwargs: dict, pattern: str
) -> None:
    def never(*args: object, **kw: object) -> None:
        raise AssertionError("an instance was built before the grid was checked")

    monkeypatch.setattr(check_instances, "generate_mmdp", never)
    monkeypatch.setattr(check_runners, "scaling_sweep", never)
    with pytest.raises(ValueError, match=pattern):
        run_check(name, **kwargs)


def test_run_check_declares_its_callables_and_flags() -> None:
    for key in ("bound", "progress"):
        with pytest.raises(TypeError, match=f"'{key}' parameter of run_check must be a callable"):
            run_check("theorem1", **{key: "x"})
    with pytest.raises(TypeError, match="'quick' parameter of run_check must be a bool"):
        run_check("theorem1", quick=1)


def test_measure_instance_checks_its_configuration() -> None:
    with pytest.raises(TypeError, match=r"'config' parameter of measure_instance .*'structure'"):
        checks.measure_instance("theorem1", {"agents": 2}, 0)
    with pytest.raises(ValueError, match=r"'config\[agents\]' parameter of measure_instance"):
        checks.measure_instance(
            "theorem1", {"agents": 0, "actions": 2, "states": 2, "structure": "mixture"}, 0
        )
    cfg = {"agents": 2, "actions": 2, "states": 2, "structure": "mixture"}
    assert checks.measure_instance("theorem1", cfg, 0)["violated"] is False
