"""Sweep runner (``sweep``): run seeds, the CSV rows, resuming after a kill, Dask vs in-process.

The run functions are defined at the top level of this module; Dask's worker processes import
them by reference (they are spawned with this process's ``sys.path``, which pytest gives the
``tests/`` directory), and the killed sweep's subprocess imports them the same way.
"""

from __future__ import annotations

import csv
import logging
import os
import signal
import subprocess
import sys
import textwrap
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tesseract_mb.sweep import SweepRunError, example_run, run_seed, run_sweep

GRID: list[dict[str, Any]] = [
    {"n": n, "scale": scale, "label": label}
    for n, scale, label in [(3, 0.5, "a"), (3, 2.0, "b,c"), (10, 0.5, 'q"uote'), (10, 1e-300, "")]
]
SEEDS = 4
TOTAL = len(GRID) * SEEDS


def draw_run(config: dict[str, Any], seed: int) -> dict[str, Any]:
    """A deterministic run with every kind of field: numpy and Python floats, int, bool, str."""
    rng = np.random.default_rng(seed)
    x = config["scale"] * rng.standard_normal(config["n"])
    return {
        "mean": x.mean(),  # numpy float64: written as its Python float's repr
        "third": float(x.sum()) / 3.0,
        "count": int(rng.integers(0, 1000)),
        "positive": bool(x.mean() > 0),
        "tag": f"{config['label']}-{config['n']}",
    }


def slow_draw_run(config: dict[str, Any], seed: int) -> dict[str, Any]:
    time.sleep(0.15)
    return draw_run(config, seed)


def failing_run(config: dict[str, Any], seed: int) -> dict[str, Any]:
    if config["label"] == "b,c":
        raise ValueError("planted failure")
    return draw_run(config, seed)


def environment_run(config: dict[str, Any], seed: int) -> dict[str, Any]:
    return {"blas_threads": os.environ.get("OPENBLAS_NUM_THREADS", "unset")}


def clashing_run(config: dict[str, Any], seed: int) -> dict[str, Any]:
    return {"seed": seed}


def list_run(config: dict[str, Any], seed: int) -> Any:
    return [seed]


def complex_run(config: dict[str, Any], seed: int) -> dict[str, Any]:
    return {"z": 1j}


def int_key_run(config: dict[str, Any], seed: int) -> dict[Any, Any]:
    return {1: 1.0}


def _sweep(fn: Any, path: Path, **kwargs: Any) -> Any:
    kwargs = {"seeds": SEEDS, "root_seed": 7, "in_process": True, "progress": False, **kwargs}
    return run_sweep(fn, GRID, output=path, **kwargs)


def _complete_rows(path: Path) -> int:
    """Rows (after the header) whose line is complete; 0 while the file does not exist."""
    try:
        return max(path.read_bytes().count(b"\n") - 1, 0)
    except FileNotFoundError:
        return 0


@pytest.fixture(scope="module")
def clean(tmp_path_factory: pytest.TempPathFactory) -> bytes:
    """The file of the uninterrupted in-process sweep, the reference for every other run."""
    path = tmp_path_factory.mktemp("clean") / "clean.csv"
    _sweep(draw_run, path)
    return path.read_bytes()


@pytest.fixture(scope="module")
def scheduler_address() -> Iterator[str]:
    """An existing 2-worker cluster, reached through its address like ``--scheduler``."""
    from dask.distributed import LocalCluster

    with LocalCluster(  # type: ignore[no-untyped-call]
        n_workers=2,
        threads_per_worker=1,
        processes=True,
        dashboard_address=None,
        silence_logs=logging.ERROR,
        scheduler_kwargs={"dashboard_address": "127.0.0.1:0"},  # not 8787, which may be taken
    ) as cluster:
        yield cluster.scheduler_address


# ---------------------------------------------------------------------- run seeds
def test_run_seed_is_stable_and_independent_of_the_grid(tmp_path: Path) -> None:
    # A pinned value: the seed must not change with the Python or numpy version or platform.
    assert run_seed(0, {"n": 3, "scale": 0.5}, 0) == run_seed(0, {"n": 3, "scale": 0.5}, 0)
    assert run_seed(0, {"n": 3, "scale": 0.5}, 0) == 3281914258729204042
    # The seeds recorded by a sweep over a reversed sub-grid are the run_seed values.
    result = run_sweep(
        draw_run, GRID[::-2], seeds=2, output=tmp_path / "s.csv", root_seed=7, in_process=True
    )
    for row in result.rows:
        config = next(c for c in GRID if c["label"] == row["label"])
        assert row["seed"] == str(run_seed(7, config, int(row["replicate"]))), row


def test_run_seed_identifies_a_config_by_its_csv_fields() -> None:
    base = run_seed(0, {"n": 3, "scale": 0.5}, 0)
    assert run_seed(0, {"scale": 0.5, "n": 3}, 0) == base, "key order must not matter"
    assert run_seed(0, {"n": np.int64(3), "scale": np.float64(0.5)}, 0) == base
    others = [
        run_seed(0, {"n": 3, "scale": 0.5}, 1),
        run_seed(1, {"n": 3, "scale": 0.5}, 0),
        run_seed(0, {"n": 4, "scale": 0.5}, 0),
        run_seed(0, {"n": 3.0, "scale": 0.5}, 0),  # 3.0 is written "3.0", not "3"
        run_seed(0, {"n": 3}, 0),
    ]
    assert len({base, *others}) == 1 + len(others), others
    seeds = {run_seed(0, {"n": 3}, r) for r in range(1000)}
    assert len(seeds) == 1000
    assert all(0 <= s < 2**63 for s in seeds)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"root_seed": -1}, ValueError, "'root_seed' parameter of run_seed"),
        ({"replicate": -1}, ValueError, "'replicate' parameter of run_seed"),
        ({"replicate": 1.0}, TypeError, "'replicate' parameter of run_seed"),
        ({"config": [("n", 3)]}, TypeError, "'config' parameter of run_seed must be a mapping"),
        ({"config": {"n": [3]}}, TypeError, r"\['n'\] must be a str, int, float, bool or None"),
        ({"config": {"seed": 3}}, ValueError, "reserves"),
    ],
)
def test_run_seed_rejects_bad_input(
    kwargs: dict[str, Any], error: type[Exception], match: str
) -> None:
    args = {"root_seed": 0, "config": {"n": 3}, "replicate": 0, **kwargs}
    with pytest.raises(error, match=match):
        run_seed(**args)


# ---------------------------------------------------------------------- rows and file
def test_rows_hold_config_replicate_seed_and_results(tmp_path: Path, clean: bytes) -> None:
    path = tmp_path / "rows.csv"
    result = _sweep(draw_run, path)
    assert (result.path, result.ran, result.skipped) == (path, TOTAL, 0)
    assert path.read_bytes() == clean
    header = ["n", "scale", "label", "replicate", "seed", "count", "mean", "positive", "tag"]
    header += ["third"]
    assert list(result.rows[0]) == header
    with open(path, newline="", encoding="utf-8") as fh:
        assert list(csv.DictReader(fh)) == result.rows, "rows differ from the file's"
    for k, row in enumerate(result.rows):
        i, r = divmod(k, SEEDS)
        assert (row["label"], row["replicate"]) == (GRID[i]["label"], str(r)), "not grid order"
        want = draw_run(GRID[i], int(row["seed"]))
        assert float(row["mean"]) == want["mean"], "floats must round-trip exactly"
        assert float(row["third"]) == want["third"]
        assert row["count"] == str(want["count"])
        assert row["positive"] == str(want["positive"])
        assert row["tag"] == want["tag"]
    assert result.rows[-1]["scale"] == "1e-300"


def test_in_process_and_local_cluster_give_identical_files(tmp_path: Path, clean: bytes) -> None:
    result = _sweep(draw_run, tmp_path / "dask.csv", in_process=False, workers=2)
    assert (result.ran, result.skipped) == (TOTAL, 0)
    assert result.path.read_bytes() == clean


def test_existing_scheduler_gives_the_same_file(
    tmp_path: Path, clean: bytes, scheduler_address: str
) -> None:
    path = tmp_path / "remote.csv"
    # Half the file made in-process, the rest on the cluster: still the same bytes.
    run_sweep(draw_run, GRID[:2], seeds=SEEDS, output=path, root_seed=7, in_process=True)
    result = _sweep(draw_run, path, in_process=False, scheduler=scheduler_address)
    assert (result.ran, result.skipped) == (TOTAL // 2, TOTAL // 2)
    assert path.read_bytes() == clean


def test_local_cluster_workers_get_single_threaded_blas(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.delenv("OPENBLAS_NUM_THREADS", raising=False)
    result = run_sweep(environment_run, [{"k": 0}], seeds=2, output=tmp_path / "env.csv", workers=1)
    assert [row["blas_threads"] for row in result.rows] == ["1", "1"]
    assert "OPENBLAS_NUM_THREADS" not in os.environ, "the caller's environment must be restored"


# ---------------------------------------------------------------------- resuming
def test_killed_sweep_resumes_without_lost_or_duplicated_rows(tmp_path: Path, clean: bytes) -> None:
    path = tmp_path / "killed.csv"
    script = textwrap.dedent(
        f"""
        import sys
        sys.path.insert(0, {str(Path(__file__).parent)!r})
        from test_sweep import slow_draw_run, _sweep
        from pathlib import Path
        _sweep(slow_draw_run, Path({str(path)!r}))
        """
    )
    env = {**os.environ, "OPENBLAS_NUM_THREADS": "1"}
    proc = subprocess.Popen([sys.executable, "-c", script], env=env)
    try:
        deadline = time.monotonic() + 60.0
        while _complete_rows(path) < 3:
            assert proc.poll() is None, f"the sweep exited ({proc.returncode}) before the kill"
            assert time.monotonic() < deadline, "the sweep wrote no rows within 60 s"
            time.sleep(0.01)
        proc.send_signal(signal.SIGKILL)
    finally:
        proc.kill()
        proc.wait()
    assert proc.returncode == -signal.SIGKILL
    before = path.read_bytes()
    n_before = _complete_rows(path)
    assert 3 <= n_before < TOTAL, f"killed with {n_before} of {TOTAL} rows"

    result = _sweep(draw_run, path)
    assert (result.skipped, result.ran) == (n_before, TOTAL - n_before)
    idents = [(row["label"], row["replicate"]) for row in result.rows]
    assert len(idents) == len(set(idents)) == TOTAL, "a run is missing or duplicated"
    after = path.read_bytes()
    assert after == clean, "the resumed file differs from the uninterrupted sweep's"
    kept = before[: before.rfind(b"\n") + 1].splitlines()
    assert set(kept) <= set(after.splitlines()), "a row written before the kill was lost"


@pytest.mark.parametrize("cut", [1, 20])
def test_truncated_last_line_is_dropped_and_redone(tmp_path: Path, clean: bytes, cut: int) -> None:
    path = tmp_path / "cut.csv"
    path.write_bytes(clean[:-cut])  # a last row killed mid-write
    result = _sweep(draw_run, path)
    assert (result.skipped, result.ran) == (TOTAL - 1, 1)
    assert path.read_bytes() == clean


def test_truncated_header_starts_over(tmp_path: Path, clean: bytes) -> None:
    path = tmp_path / "header.csv"
    path.write_bytes(clean[:10])
    result = _sweep(draw_run, path)
    assert (result.skipped, result.ran) == (0, TOTAL)
    assert path.read_bytes() == clean


def test_rows_of_other_runs_are_kept(tmp_path: Path, clean: bytes) -> None:
    path = tmp_path / "more.csv"
    path.write_bytes(clean)
    result = _sweep(draw_run, path, seeds=SEEDS - 1)
    assert (result.skipped, result.ran) == (TOTAL - len(GRID), 0)
    assert [row["replicate"] for row in result.rows[-len(GRID) :]] == [str(SEEDS - 1)] * 4
    assert sorted(path.read_bytes().splitlines()) == sorted(clean.splitlines())
    # Asked for every replicate again, the file is back in grid order.
    assert _sweep(draw_run, path).ran == 0
    assert path.read_bytes() == clean


def test_failing_run_stops_the_sweep_and_keeps_its_rows(tmp_path: Path, clean: bytes) -> None:
    path = tmp_path / "fail.csv"
    with pytest.raises(SweepRunError, match=r"configs\[1\] = .*'b,c'.*replicate 0 \(seed \d+\)"):
        _sweep(failing_run, path)
    assert _complete_rows(path) == SEEDS, "the rows of configs[0] must stay"
    assert _sweep(draw_run, path).skipped == SEEDS
    assert path.read_bytes() == clean


def test_failing_run_on_dask(tmp_path: Path, scheduler_address: str) -> None:
    with pytest.raises(SweepRunError, match="raised ValueError: planted failure") as info:
        _sweep(failing_run, tmp_path / "f.csv", in_process=False, scheduler=scheduler_address)
    assert isinstance(info.value.__cause__, ValueError)
    assert info.value.config["label"] == "b,c"
    assert info.value.seed == run_seed(7, GRID[1], info.value.replicate)


@pytest.mark.parametrize(
    ("fn", "error", "match"),
    [
        (clashing_run, ValueError, r"has the fields \['seed'\], which are configuration keys"),
        (list_run, TypeError, r"must return a dict .* configs\[0\] = .* is a list"),
        (complex_run, TypeError, r"Field 'z' of the result of the run of configs\[0\]"),
        (int_key_run, TypeError, "keys of the result of the run of configs"),
    ],
)
def test_bad_results_are_refused(
    tmp_path: Path, fn: Any, error: type[Exception], match: str
) -> None:
    path = tmp_path / "bad.csv"
    with pytest.raises(error, match=match):
        _sweep(fn, path)
    assert not path.exists() or _complete_rows(path) == 0


# ---------------------------------------------------------------------- bad files and input
def test_header_mismatch_names_the_file_and_the_columns(tmp_path: Path, clean: bytes) -> None:
    path = tmp_path / "other.csv"
    path.write_bytes(clean)
    configs = [{"n": c["n"], "label": c["label"], "scale": c["scale"]} for c in GRID]
    with pytest.raises(ValueError, match=r"other\.csv.*the same keys in another order"):
        run_sweep(draw_run, configs, seeds=SEEDS, output=path, root_seed=7, in_process=True)
    path.write_bytes(clean[:-3])  # and with a last line cut short
    configs = [{"n": c["n"]} for c in GRID[::2]]
    with pytest.raises(ValueError, match=r"columns are \['n', 'scale', 'label'\] but the conf"):
        run_sweep(draw_run, configs, seeds=SEEDS, output=path, in_process=True)
    assert path.read_bytes() == clean[:-3], "a refused file must be left alone"


def test_another_root_seed_is_refused(tmp_path: Path, clean: bytes) -> None:
    path = tmp_path / "seeded.csv"
    path.write_bytes(clean)
    with pytest.raises(ValueError, match="another root_seed"):
        _sweep(draw_run, path, root_seed=8)


def test_results_with_other_fields_are_refused(tmp_path: Path, clean: bytes) -> None:
    path = tmp_path / "fields.csv"
    path.write_bytes(clean[: clean.rfind(b"\n", 0, -1) + 1])
    with pytest.raises(ValueError, match=r"missing \['count'"):
        _sweep(example_run, path)


@pytest.mark.parametrize(
    ("kwargs", "error", "match"),
    [
        ({"seeds": 0}, ValueError, r"'seeds' parameter of run_sweep must be an int in \[1, inf\)"),
        ({"seeds": 2.0}, TypeError, "'seeds' parameter"),
        ({"configs": []}, ValueError, "'configs' parameter of run_sweep must hold at least one"),
        ({"configs": {"n": 3}}, TypeError, "'configs' parameter of run_sweep must be a sequence"),
        ({"workers": 0}, ValueError, "'workers' parameter of run_sweep"),
        ({"root_seed": -1}, ValueError, "'root_seed' parameter of run_sweep"),
        ({"fn": "draw_run"}, TypeError, "'fn' parameter of run_sweep must be callable"),
        ({"scheduler": 8786}, TypeError, "'scheduler' parameter"),
        ({"scheduler": "tcp://127.0.0.1:1"}, ValueError, "must be None with in_process=True"),
        ({"output": "missing/dir/x.csv"}, ValueError, "'output' parameter of run_sweep"),
        ({"configs": [{"n": 1}, {"m": 1}]}, ValueError, r"configs\[1\] has the keys \['m'\]"),
        ({"configs": [{"n": 1}, {"n": np.int64(1)}]}, ValueError, "same configuration as"),
        ({"configs": [{"n": 1}, {"replicate": 1}]}, ValueError, "reserves"),
        ({"configs": [{"n": "a\nb"}]}, ValueError, "line break"),
        ({"configs": [{"n": 1j}]}, TypeError, r"configs\[0\]\['n'\] must be a str, int, float"),
    ],
)
def test_run_sweep_rejects_bad_input(
    tmp_path: Path, kwargs: dict[str, Any], error: type[Exception], match: str
) -> None:
    args = {
        "fn": draw_run,
        "configs": GRID,
        "seeds": 1,
        "output": tmp_path / "x.csv",
        "in_process": True,
        **kwargs,
    }
    if isinstance(args["output"], str):
        args["output"] = tmp_path / args["output"]
    with pytest.raises(error, match=match):
        run_sweep(**args)
    assert not (tmp_path / "x.csv").exists(), "nothing must be written before validation"


def test_progress_bar_goes_to_stderr_only_on_a_terminal(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    configs = [{"n": 5}]
    run_sweep(example_run, configs, seeds=2, output=tmp_path / "a.csv", in_process=True)
    assert capsys.readouterr() == ("", ""), "no bar when stderr is not a terminal"
    monkeypatch.setattr(sys.stderr, "isatty", lambda: True)
    run_sweep(example_run, configs, seeds=3, output=tmp_path / "a.csv", in_process=True)
    out, err = capsys.readouterr()
    assert out == ""
    assert "sweep" in err
    assert "3/3" in err
