"""Experiments: every quick sweep writes its CSV and figures, deterministically, with results
that a broken pipeline would get wrong (ALS below tabular, the planner's gamma^t decay at
sufficient rank and its residual below it, no Theorem 3 violations)."""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest

from tesseract_mb.cli import main
from tesseract_mb.experiments import _SPECS, EXPERIMENTS, run_experiment


def _rows(path: Path) -> list[dict[str, str]]:
    with path.open(newline="") as fh:
        return list(csv.DictReader(fh))


@pytest.fixture(scope="module")
def quick_runs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, object]:
    out = tmp_path_factory.mktemp("experiments")
    return {
        name: run_experiment(name, output_dir=out, quick=True, in_process=True, progress=False)
        for name in EXPERIMENTS
    }


@pytest.mark.parametrize("name", EXPERIMENTS)
def test_quick_experiment_writes_csv_png_and_svg(name: str, quick_runs: dict) -> None:
    res = quick_runs[name]
    spec = _SPECS[name]
    assert res.csv.name == f"{name}-quick.csv"
    rows = _rows(res.csv)
    assert len(rows) == len(spec.configs(True, spec.quick_seeds, 0))
    for fig in res.figures:
        assert fig.stat().st_size > 10_000, fig
    assert {f.suffix for f in res.figures} == {".png", ".svg"}
    assert res.figures[0].read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert b"<svg" in res.figures[1].read_bytes()[:2000]


def test_sample_vs_error_als_beats_tabular_and_errors_fall(quick_runs: dict) -> None:
    rows = _rows(quick_runs["sample-vs-error"].csv)
    grid = sorted({int(r["samples"]) for r in rows})
    bottom, second, top = grid[0], grid[1], grid[-1]

    def median(method: str, n: int, key: str = "reward_relative") -> float:
        vals = [float(r[key]) for r in rows if r["method"] == method and int(r["samples"]) == n]
        return float(np.median(vals))

    for key in ("reward_relative", "transition_relative"):
        # Measured at 20 D per state: ALS 0.21 / 0.23, tabular 0.48 / 0.40.
        assert median("als", second, key) < 0.6 * median("tabular", second, key), key
        assert median("als", top, key) < median("tabular", top, key), key
        assert median("als", top, key) < median("als", bottom, key), key
    # ALS is near the parametric floor at the largest N (measured 0.9x; 3x allowed).
    floor = median("als", top, "reward_floor")
    assert median("als", top) < 3 * floor


def test_planner_decays_like_gamma_at_sufficient_rank_and_stalls_below(quick_runs: dict) -> None:
    rows = _rows(quick_runs["planner"].csv)
    by_rank: dict[int, list[np.ndarray]] = {}
    for r in rows:
        by_rank.setdefault(int(r["rank"]), []).append(
            np.array([float(x) for x in r["errors"].split(";")])
        )
    bound = int(rows[0]["bound"])
    gamma = float(rows[0]["gamma"])
    for errs in by_rank[bound]:
        ratios = errs[1:] / errs[:-1]
        np.testing.assert_allclose(ratios[-5:], gamma, rtol=0.02)
    for errs in by_rank[1]:
        assert errs[-1] > 10 * by_rank[bound][0][-1]  # rank 1 stalls at its residual


def test_theorem3_experiment_has_no_violations(quick_runs: dict) -> None:
    rows = _rows(quick_runs["theorem3"].csv)
    assert rows
    assert all(r["violated"] == "False" for r in rows)
    assert max(float(r["tightness"]) for r in rows if r["vacuous"] == "False") <= 1


def test_same_seed_same_files_and_resume_skips_everything(tmp_path: Path) -> None:
    a = run_experiment(
        "theorem3", output_dir=tmp_path / "a", quick=True, in_process=True, progress=False
    )
    b = run_experiment(
        "theorem3", output_dir=tmp_path / "b", quick=True, in_process=True, progress=False
    )
    for x, y in zip((a.csv, *a.figures), (b.csv, *b.figures), strict=True):
        assert x.read_bytes() == y.read_bytes(), x.name
    again = run_experiment(
        "theorem3", output_dir=tmp_path / "a", quick=True, in_process=True, progress=False
    )
    assert again.sweep.ran == 0
    assert again.sweep.skipped == len(_rows(a.csv))
    other = run_experiment(
        "theorem3",
        output_dir=tmp_path / "c",
        quick=True,
        in_process=True,
        progress=False,
        root_seed=1,
    )
    assert other.csv.read_bytes() != a.csv.read_bytes()


def test_cli_experiment_json_and_bad_input(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    args = ["experiment", "theorem3", "--quick", "--in-process", "-o", str(tmp_path), "--json"]
    assert main(args) == 0
    doc = json.loads(capsys.readouterr().out)
    assert doc["rows"] == doc["ran"] > 0
    assert Path(doc["csv"]).exists()
    assert main([*args[:-1], "--scheduler", "tcp://127.0.0.1:1"]) == 2
    assert "exclude" in capsys.readouterr().err
    with pytest.raises(ValueError, match="'name'"):
        run_experiment("nope", output_dir=tmp_path)
    with pytest.raises(ValueError, match="'seeds'"):
        run_experiment("planner", output_dir=tmp_path, seeds=0)


def test_tensor_games_quick_has_every_method_and_a_figure_per_panel(quick_runs: dict) -> None:
    from tesseract_mb.experiments import GAME_METHODS

    res = quick_runs["tensor-games"]
    rows = _rows(res.csv)
    assert {r["method"] for r in rows} == set(GAME_METHODS)
    names = {f.name for f in res.figures}
    for key in "abcd":
        assert {f"tensor-games-quick-{key}.png", f"tensor-games-quick-{key}.svg"} <= names
    # Every method sees the same instances and the same step budget.
    for method in GAME_METHODS:
        mine = [r for r in rows if r["method"] == method]
        assert {r["steps"] for r in mine} == {"50;100;150;200;250;300"}
        assert {r["model_seed"] for r in mine} <= {r["model_seed"] for r in rows}
        for r in mine:
            curve = [float(x) for x in r["reward"].split(";")]
            assert all(0.0 <= v <= 1.0 + 1e-12 for v in curve), (method, curve)


def test_tensor_games_tesseract_finds_the_optimum_and_tabular_is_monotone() -> None:
    """n = 4, |U| = 8, game rank 4, 600 steps: Algorithm 1 at rank 4 ends at the optimum on
    three seeds (measured: first at 300-400 steps); the tabular baseline's greedy joint action
    is the best one seen, so its true reward never decreases."""
    from tesseract_mb.experiments import tensor_games_run

    base = {"agents": 4, "actions": 8, "game_rank": 4, "iterations": 6, "chains": 100}
    for seed in range(3):
        cfg = {**base, "method": "tesseract", "approx_rank": 4, "instance": 0, "model_seed": seed}
        curve = [float(x) for x in tensor_games_run(cfg, 7)["reward"].split(";")]
        assert curve[-1] == pytest.approx(1.0, abs=1e-12), (seed, curve)
        tab = {**cfg, "method": "tabular", "approx_rank": 0}
        out = tensor_games_run(tab, 7)
        assert out["steps"] == "100;200;300;400;500;600"
        values = [float(x) for x in out["reward"].split(";")]
        assert all(0 <= v <= 1 + 1e-12 for v in values)
        assert all(b >= a for a, b in zip(values, values[1:], strict=False)), values


def test_experiment_refuses_a_csv_of_another_seed(tmp_path: Path) -> None:
    """The figure is drawn from the CSV, so rows of another sweep must not be mixed in."""
    run_experiment("theorem3", output_dir=tmp_path, quick=True, in_process=True, progress=False)
    before = (tmp_path / "theorem3-quick.csv").read_bytes()
    with pytest.raises(ValueError, match="not runs of this sweep"):
        run_experiment(
            "theorem3",
            output_dir=tmp_path,
            quick=True,
            in_process=True,
            progress=False,
            root_seed=1,
        )
    assert (tmp_path / "theorem3-quick.csv").read_bytes() == before


def test_a_scheduler_address_that_is_not_dask_fails_fast(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """A port that accepts connections but never speaks Dask: a clear OSError, no hang."""
    import socket
    import time

    from tesseract_mb import _sweep_runs

    monkeypatch.setattr(_sweep_runs, "_CONNECT_TIMEOUT", 2)
    server = socket.socket()
    server.bind(("127.0.0.1", 0))
    server.listen()
    address = f"tcp://127.0.0.1:{server.getsockname()[1]}"
    t0 = time.perf_counter()
    try:
        with pytest.raises(OSError, match="Could not connect to the Dask scheduler"):
            run_experiment(
                "planner", output_dir=tmp_path, quick=True, scheduler=address, progress=False
            )
    finally:
        server.close()
    assert time.perf_counter() - t0 < 30
