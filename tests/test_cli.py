"""The command line, run in-process through ``tesseract_mb.cli.main`` (and once as a script)."""

from __future__ import annotations

import json
import math
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import tesseract_mb as tm
from tesseract_mb.cli import main


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main(list(argv))
    out, err = capsys.readouterr()
    return code, out, err


def estimate_json(capsys: pytest.CaptureFixture[str], *extra: str) -> dict:
    if "--method" not in extra:
        extra = (*extra, "--method", "tabular")
    code, out, err = run(
        capsys,
        "estimate",
        "--agents",
        "3",
        "--actions",
        "4",
        "--states",
        "2",
        "--samples",
        "3000",
        "--json",
        *extra,
    )
    assert code == 0, err
    return json.loads(out)


def test_estimate_defaults_print_a_table(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(capsys, "estimate", "--agents", "3", "--actions", "8", "--quiet")
    assert code == 0, err
    lines = out.strip().splitlines()
    header = next(line for line in lines if line.startswith("method"))
    for col in ("samples", "||R^-R||_F", "rel", "||P^-P||_F", "seconds"):
        assert col in header
    assert [line.split()[0] for line in lines[-5:]] == [
        "tabular",
        "rtpm",
        "als",
        "als-mom",
        "square-deal",
    ]
    row = next(line for line in lines if line.startswith("tabular"))
    fields = row.split()
    assert fields[1] == "20000"  # the default sample count
    numbers = [float(x) for x in fields[2:]]
    assert all(math.isfinite(x) and x >= 0 for x in numbers)
    # 20000 samples over 512 joint actions in 3 states: the tabular relative errors are
    # well below 1 but far from 0 (Bernoulli noise).
    assert 0.05 < numbers[1] < 1.0
    assert 0.05 < numbers[3] < 1.0
    assert err == ""  # no progress bar when stderr is not a terminal


def test_estimate_json_records_seed_config_version_and_errors(
    capsys: pytest.CaptureFixture[str],
) -> None:
    doc = estimate_json(capsys, "--seed", "7")
    assert doc["tesseract_mb_version"] == tm.__version__
    assert doc["seed"] == 7
    assert doc["config"]["model"]["agents"] == 3
    assert doc["config"]["data"]["samples"] == 3000
    assert doc["model"]["n_states"] == 2
    assert sum(doc["state_counts"]) == 3000
    (row,) = doc["results"]
    assert row["method"] == "tabular"
    assert row["samples"] == 3000
    for key in (
        "reward_error",
        "reward_relative",
        "transition_error",
        "transition_relative",
        "epsilon",
        "seconds",
    ):
        assert math.isfinite(row[key]), key
        assert row[key] >= 0, key


def test_estimate_runs_every_method_and_als_beats_tabular(
    capsys: pytest.CaptureFixture[str],
) -> None:
    doc = estimate_json(capsys, "--method", "tabular,rtpm,als,als-mom", "--samples", "6000")
    rows = {r["method"]: r for r in doc["results"]}
    assert set(rows) == {"tabular", "rtpm", "als", "als-mom"}
    # 6000 samples over 64 joint actions in 2 states: the rank-2 fit pools information
    # across joint actions and must beat the per-entry means clearly.
    assert rows["als"]["reward_relative"] < 0.7 * rows["tabular"]["reward_relative"]
    assert rows["als"]["transition_relative"] < 0.7 * rows["tabular"]["transition_relative"]
    assert rows["tabular"]["diagnostics"] is None
    diag = rows["als"]["diagnostics"]
    assert diag["max_row_sum_rms"] < 1e-9  # P-hat rows sum to one for every joint action
    assert diag["unvisited_states"] == []
    # RTPM estimates every slice separately; its rows are then completed to sum to one and
    # shrunk where negative, so its P-hat is a distribution like ALS's ...
    rtpm = rows["rtpm"]["diagnostics"]
    assert rtpm["max_row_sum_rms"] < 1e-9
    assert rtpm["min_probability"] >= 0.0
    # ... and the slices as fitted are not (which the diagnostics say).
    doc = estimate_json(
        capsys, "--method", "rtpm", "--samples", "6000", "--fit-rtpm-rows", "as-fitted"
    )
    assert doc["results"][0]["diagnostics"]["max_row_sum_rms"] > 1e-6
    # With ~90 samples per joint action, tabular is good here; RTPM is consistent but noisy.
    assert rows["rtpm"]["reward_relative"] < 0.5


def test_estimate_takes_the_huber_reward_loss(capsys: pytest.CaptureFixture[str]) -> None:
    doc = estimate_json(capsys, "--method", "als", "--fit-reward-loss", "huber")
    assert doc["results"][0]["reward_relative"] < 1.0
    assert main(["estimate", "--method", "rtpm", "--fit-reward-loss", "huber"]) == 2
    assert "--fit-reward-loss" in capsys.readouterr().err


def test_auto_ranks_in_estimate_and_run(capsys: pytest.CaptureFixture[str]) -> None:
    auto = ["--fit-reward-rank", "auto", "--fit-transition-rank", "auto"]
    doc = estimate_json(capsys, "--method", "tabular,als", *auto)
    rows = {r["method"]: r for r in doc["results"]}
    assert rows["als"]["reward_relative"] < rows["tabular"]["reward_relative"]
    chosen = rows["als"]["diagnostics"]  # the ranks chosen per state are in the JSON
    n_states = doc["model"]["n_states"]
    assert len(chosen["reward_ranks"]) == len(chosen["transition_ranks"]) == n_states
    assert all(0 <= k <= 6 for k in chosen["reward_ranks"])
    # 'auto' goes with als only, and for both tensors.
    for bad in (
        ["estimate", "--method", "rtpm", *auto],
        ["estimate", "--fit-reward-rank", "auto"],
        ["run", "--game", "tensor", "--agents", "3", "--actions", "3", "--method", "rtpm", *auto],
    ):
        assert main(bad) == 2, bad
        err = capsys.readouterr().err
        assert "--fit-reward-rank auto and --fit-transition-rank auto go together" in err, err
        assert "Traceback" not in err


def test_square_deal_runs_where_the_size_allows(capsys: pytest.CaptureFixture[str]) -> None:
    doc = estimate_json(capsys, "--method", "tabular,square-deal")
    rows = {r["method"]: r for r in doc["results"]}
    assert rows["square-deal"]["reward_relative"] < 1.0
    assert doc["skipped"] == []
    doc = estimate_json(
        capsys, "--method", "tabular,square-deal", "--square-deal-max-entries", "10"
    )
    assert [r["method"] for r in doc["results"]] == ["tabular"]
    assert "square-deal skipped" in doc["skipped"][0]


def _without_times(doc: dict) -> dict:
    for row in doc["results"]:
        row.pop("seconds")
    return doc


def test_estimate_is_reproducible_from_its_seed(capsys: pytest.CaptureFixture[str]) -> None:
    a = _without_times(estimate_json(capsys, "--seed", "3"))
    b = _without_times(estimate_json(capsys, "--seed", "3"))
    c = _without_times(estimate_json(capsys, "--seed", "4"))
    assert a == b
    assert a["results"] != c["results"]


def test_estimate_matches_the_library(capsys: pytest.CaptureFixture[str]) -> None:
    """The CLI numbers are the library's numbers for the seeds it documents."""
    doc = estimate_json(capsys, "--seed", "5", "--reward-noise", "none")
    model_rng, sample_rng = (np.random.default_rng(s) for s in np.random.SeedSequence(5).spawn(2))
    mmdp = tm.generate_mmdp(3, 4, 2, rng=model_rng)
    pol_rng, rng = sample_rng.spawn(2)
    del pol_rng
    data = tm.sample_transitions(
        mmdp, tm.uniform_policy(2, 3, 4), 3000, reward_noise="none", rng=rng
    )
    errors = tm.model_errors(mmdp, tm.fit_tabular(data))
    assert doc["results"][0]["reward_error"] == pytest.approx(errors.reward_error, rel=1e-12)
    assert doc["results"][0]["transition_error"] == pytest.approx(
        errors.transition_error, rel=1e-12
    )


def test_generate_sample_estimate_through_files(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    model = tmp_path / "m.npz"
    data = tmp_path / "d.npz"
    code, out, err = run(
        capsys,
        "generate",
        "--agents",
        "4",
        "--actions",
        "5",
        "--states",
        "3",
        "--structure",
        "independent",
        "-o",
        str(model),
        "--json",
    )
    assert code == 0, err
    doc = json.loads(out)
    assert doc["output"] == str(model)
    mmdp = tm.load_mmdp(model)
    assert mmdp.structure == "independent"
    assert (mmdp.n_agents, mmdp.n_actions, mmdp.n_states) == (4, 5, 3)

    code, out, err = run(
        capsys,
        "sample",
        "-m",
        str(model),
        "--samples",
        "2500",
        "--policy",
        "random",
        "--delta",
        "0.05",
        "-o",
        str(data),
    )
    assert code == 0, err
    ds = tm.load_dataset(data)
    assert ds.n_samples == 2500
    assert ds.policies.min() >= 0.05 - 1e-12  # the --delta floor reached the policy

    code, out, err = run(
        capsys, "estimate", "-m", str(model), "-d", str(data), "--json", "--method", "tabular"
    )
    assert code == 0, err
    row = json.loads(out)["results"][0]
    expected = tm.model_errors(mmdp, tm.fit_tabular(ds))
    assert row["reward_error"] == pytest.approx(expected.reward_error, rel=1e-12)
    assert row["samples"] == 2500


def test_generate_tensor_game(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    path = tmp_path / "g.npz"
    code, _, err = run(
        capsys,
        "generate",
        "--structure",
        "game",
        "--agents",
        "3",
        "--actions",
        "4",
        "--reward-rank",
        "3",
        "-o",
        str(path),
    )
    assert code == 0, err
    game = tm.load_mmdp(path)
    assert game.n_states == 1
    assert game.gamma == 0.0
    assert tm.cp.to_dense(game.reward(0)).max() == pytest.approx(1.0, abs=1e-12)


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["estimate", "--agents", "0"], "--agents"),
        (["estimate", "--reward-rank", "0"], "--reward-rank"),
        (["estimate", "--transition-rank", "-1"], "--transition-rank"),
        (["estimate", "--gamma", "1"], "--gamma"),
        (["estimate", "--gamma", "nan"], "--gamma"),
        (["estimate", "--samples", "0"], "--samples"),
        (["estimate", "--method", "foo"], "foo"),
        (["estimate", "--structure", "bad"], "--structure"),
        (["estimate", "--reward-noise", "laplace"], "--reward-noise"),
        (["estimate", "--seed", "-3"], "--seed"),
        (["sample"], "--model"),
        (["frobnicate"], "frobnicate"),
        (["estimate", "--policy", "random", "--delta", "0.9"], "delta"),
    ],
)
def test_bad_options_give_one_line_errors(
    capsys: pytest.CaptureFixture[str], argv: list[str], fragment: str
) -> None:
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse usage errors exit through SystemExit
        code = exc.code
    _, err = capsys.readouterr()
    assert code == 2
    assert len(err.strip().splitlines()) == 1, err
    assert "Traceback" not in err
    assert fragment in err


def test_bad_files_give_one_line_errors(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    garbage = tmp_path / "garbage.npz"
    garbage.write_bytes(b"not an npz at all")
    foreign = tmp_path / "foreign.npz"
    np.savez(foreign, x=np.arange(3))
    model = tmp_path / "m.npz"
    other = tmp_path / "other.npz"
    data = tmp_path / "d.npz"
    assert (
        main(["generate", "--agents", "2", "--actions", "3", "--states", "2", "-o", str(model)])
        == 0
    )
    assert (
        main(["generate", "--agents", "3", "--actions", "3", "--states", "2", "-o", str(other)])
        == 0
    )
    assert main(["sample", "-m", str(model), "--samples", "100", "-o", str(data)]) == 0
    capsys.readouterr()
    cases = [
        (["sample", "-m", str(garbage)], "not an .npz"),
        (["sample", "-m", str(foreign)], "format tag"),
        (["sample", "-m", str(tmp_path / "missing.npz")], "does not exist"),
        (["estimate", "-m", str(data)], "format tag"),
        (["estimate", "-d", str(tmp_path / "logs.csv")], "does not exist"),
        (["estimate", "-m", str(other), "-d", str(data)], "--data"),
        (["generate", "-o", str(tmp_path / "no" / "such" / "dir.npz")], "does not exist"),
    ]
    for argv, fragment in cases:
        code = main(argv)
        _, err = capsys.readouterr()
        assert code == 2, argv
        assert len(err.strip().splitlines()) == 1, (argv, err)
        assert fragment in err, (argv, err)
    assert not (tmp_path / "no").exists()


def test_failed_write_leaves_previous_file(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "m.npz"
    assert main(["generate", "--agents", "2", "--actions", "3", "-o", str(path)]) == 0
    before = path.read_bytes()

    def boom(*args: object, **kwargs: object) -> None:
        raise OSError("disk full")

    monkeypatch.setattr(np, "savez_compressed", boom)
    code = main(["generate", "--agents", "3", "--actions", "3", "-o", str(path)])
    _, err = capsys.readouterr()
    assert code == 2
    assert "disk full" in err
    assert path.read_bytes() == before
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.npz"]


def test_help_and_version(capsys: pytest.CaptureFixture[str]) -> None:
    for cmd in ("generate", "sample", "estimate"):
        with pytest.raises(SystemExit) as exc:
            main([cmd, "--help"])
        assert exc.value.code == 0
        out, _ = capsys.readouterr()
        assert "--seed" in out
        assert "--json" in out
    with pytest.raises(SystemExit):
        main(["--version"])
    out, _ = capsys.readouterr()
    assert tm.__version__ in out


@pytest.mark.skipif(shutil.which("tesseract-mb") is None, reason="console script not installed")
def test_console_script_errors_without_traceback(tmp_path: Path) -> None:
    bad = tmp_path / "bad.npz"
    bad.write_text("hello")
    proc = subprocess.run(
        ["tesseract-mb", "sample", "-m", str(bad)], capture_output=True, text=True, check=False
    )
    assert proc.returncode == 2
    assert "Traceback" not in proc.stderr
    assert proc.stderr.count("\n") == 1
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "tesseract_mb.cli",
            "estimate",
            "--agents",
            "2",
            "--actions",
            "3",
            "--samples",
            "200",
            "--quiet",
        ],
        capture_output=True,
        text=True,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr
    assert "tabular" in proc.stdout


def test_docs_cli_page_matches_help() -> None:
    """docs/cli.md is the --help text of every command (regenerate: python docs/gen_cli.py)."""
    import importlib.util
    from pathlib import Path

    path = Path(__file__).resolve().parents[1] / "docs" / "gen_cli.py"
    spec = importlib.util.spec_from_file_location("gen_cli", path)
    assert spec is not None
    assert spec.loader is not None
    gen = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(gen)
    assert gen.PAGE.read_text() == gen.render(), "docs/cli.md is stale: run python docs/gen_cli.py"


# ---------------------------------------------------------------------- plan and run
def test_plan_matches_the_library(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    from tesseract_mb.planning import evaluate_policy, policy_iteration

    path = tmp_path / "m.npz"
    m = tm.generate_mmdp(3, 4, 2, rng=5)
    tm.save_mmdp(m, path)
    code, out, err = run(
        capsys, "plan", "--model", str(path), "--rank", "2", "--iterations", "5", "--json"
    )
    assert code == 0, err
    doc = json.loads(out)
    ev = evaluate_policy(m, tm.uniform_policy(2, 3, 4))
    np.testing.assert_allclose(doc["evaluation"]["values"], ev.v, rtol=1e-12)
    assert len(doc["iteration"]["errors"]) == 6
    opt = policy_iteration(m)
    np.testing.assert_allclose(doc["policy_iteration"]["values"], opt.evaluation.v, rtol=1e-12)
    assert doc["policy_iteration"]["actions"] == opt.actions.tolist()
    assert doc["policy_iteration"]["exact_greedy"] is True


def test_plan_table_at_ten_agents(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(
        capsys, "plan", "--agents", "10", "--actions", "10", "--states", "3", "--quiet"
    )
    assert code == 0, err
    assert "1e+10 joint actions" in out
    assert "best-response greedy steps" in out
    assert out.count("joint action [") == 3


def test_run_tensor_game(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(
        capsys,
        "run",
        "--game",
        "tensor",
        "--agents",
        "4",
        "--actions",
        "5",
        "--reward-rank",
        "3",
        "--episodes",
        "4",
        "--episode-length",
        "1",
        "--chains",
        "300",
        "--json",
    )
    assert code == 0, err
    doc = json.loads(out)
    assert doc["model"]["structure"] == "game"
    assert doc["config"]["reward_noise"] == "none"
    assert doc["history"]["samples"] == [300, 600, 900, 1200]
    assert doc["optimal_values"] == [pytest.approx(1.0)]
    assert doc["history"]["greedy_reward"][-1] == pytest.approx(1.0)


def test_run_mmdp_table(capsys: pytest.CaptureFixture[str]) -> None:
    code, out, err = run(
        capsys,
        "run",
        "--agents",
        "2",
        "--actions",
        "3",
        "--episodes",
        "2",
        "--chains",
        "50",
        "--q-rank",
        "3",
        "--quiet",
    )
    assert code == 0, err
    assert out.splitlines()[1].split()[:3] == ["episode", "samples", "R"]
    assert len(out.splitlines()) == 5  # description, header, rule, 2 episodes


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["run", "--delta", "0.9"], "'delta'"),
        (["run", "--episodes", "0"], "--episodes"),
        (["plan", "--gamma", "1"], "--gamma"),
        (["plan", "--rank", "0"], "--rank"),
    ],
)
def test_plan_and_run_bad_input(
    capsys: pytest.CaptureFixture[str], argv: list[str], match: str
) -> None:
    try:
        code = main(argv)
    except SystemExit as exc:  # argparse usage errors
        code = int(exc.code or 0)
    out, err = capsys.readouterr()
    assert code == 2
    assert match in err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1


def test_plan_gamma_overrides_the_file(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    from tesseract_mb.planning import evaluate_policy

    path = tmp_path / "m.npz"
    m = tm.generate_mmdp(2, 3, 2, gamma=0.5, rng=1)
    tm.save_mmdp(m, path)
    code, out, err = run(
        capsys, "plan", "--model", str(path), "--gamma", "0.99", "--no-improve", "--json"
    )
    assert code == 0, err
    doc = json.loads(out)
    assert doc["model"]["gamma"] == 0.99
    want = evaluate_policy(m, tm.uniform_policy(2, 2, 3), gamma=0.99).v
    np.testing.assert_allclose(doc["evaluation"]["values"], want, rtol=1e-12)


@pytest.mark.parametrize(
    ("argv", "match"),
    [
        (["run", "--game", "tensor", "--model", "m.npz"], "cannot be combined with --model"),
        (["plan", "--structure", "game", "--gamma", "0.5"], "--gamma does not apply"),
    ],
)
def test_conflicting_model_options(
    capsys: pytest.CaptureFixture[str], argv: list[str], match: str
) -> None:
    code, out, err = run(capsys, *argv)
    assert code == 2
    assert match in err
    assert out == ""


def test_run_json_is_strict_when_regret_is_unknown(capsys: pytest.CaptureFixture[str]) -> None:
    """Above 10^6 joint actions the optimum is not computed: regret is null, not NaN."""
    code, out, err = run(
        capsys,
        *("run", "--agents", "7", "--actions", "8", "--states", "2", "--episodes", "1"),
        *("--chains", "20", "--episode-length", "1", "--json"),
    )
    assert code == 0, err

    def refuse(name: str) -> None:
        raise ValueError(f"non-standard JSON constant {name}")

    doc = json.loads(out, parse_constant=refuse)
    assert doc["history"]["regret"] == [None]
    assert doc["optimal_values"] is None


@pytest.mark.parametrize(
    ("error", "status", "says"),
    [
        (MemoryError("cannot allocate"), 3, "out of memory"),
        (OverflowError("too large"), 4, "numeric overflow"),
        (KeyboardInterrupt(), 130, "interrupted"),
        (ValueError("The 'x' parameter is bad."), 2, "The 'x' parameter is bad."),
    ],
)
def test_errors_are_one_line_with_distinct_statuses_unless_debug(
    error: BaseException, status: int, says: str, monkeypatch: pytest.MonkeyPatch, capsys
) -> None:
    from tesseract_mb.cli import generate

    def boom(args: object) -> int:
        raise error

    monkeypatch.setattr(generate, "_cmd_generate", boom)
    assert main(["generate", "--agents", "2", "--actions", "2"]) == status
    err = capsys.readouterr().err
    assert says in err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    with pytest.raises(type(error)):
        main(["--debug", "generate", "--agents", "2", "--actions", "2"])


def test_huge_integers_end_in_one_line_not_a_traceback(capsys) -> None:
    huge = "99999999999999999999"
    for argv in (
        ["run", "--game", "tensor", "--agents", "3", "--actions", "3", "--episodes", huge],
        ["estimate", "--method", "als-mom", "--folds", huge],
    ):
        try:
            status = main(argv)
        except SystemExit as exc:  # argparse refuses the value itself
            status = exc.code
        assert status == 2, argv
        err = capsys.readouterr().err
        assert err.count("\n") == 1, err
        assert "Traceback" not in err
        assert "--episodes" in err or "--folds" in err  # the option is named


def test_outputs_never_replace_a_fifo_a_symlink_or_a_directory(tmp_path, capsys) -> None:
    import os

    fifo = tmp_path / "pipe.npz"
    os.mkfifo(fifo)
    real = tmp_path / "real.npz"
    real.write_bytes(b"keep me")
    link = tmp_path / "link.npz"
    link.symlink_to(real)
    folder = tmp_path / "dir.npz"
    folder.mkdir()
    for target, says in (
        (fifo, "not a regular file"),
        (link, "symbolic link"),
        (folder, "directory"),
    ):
        assert main(["generate", "--agents", "2", "--actions", "2", "-o", str(target)]) == 2
        assert says in capsys.readouterr().err
    assert fifo.is_fifo()
    assert link.is_symlink()
    assert folder.is_dir()
    assert real.read_bytes() == b"keep me"
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "dir.npz",
        "link.npz",
        "pipe.npz",
        "real.npz",
    ]
    # A regular file is replaced atomically, leaving no temporary file behind.
    assert main(["generate", "--agents", "2", "--actions", "2", "-o", str(real)]) == 0
    assert real.read_bytes() != b"keep me"
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".tmp")]


def test_experiment_output_parents_are_created_only_when_asked(tmp_path, capsys) -> None:
    deep = tmp_path / "a" / "b"
    argv = ["experiment", "planner", "--quick", "--quiet", "--in-process", "-o", str(deep)]
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert str(tmp_path / "a") in err
    assert "--parents" in err
    assert not (tmp_path / "a").exists()


def test_messages_name_what_is_wrong(tmp_path, capsys) -> None:
    (tmp_path / "d.npz").mkdir()
    cases = [
        (["plan", "-m", str(tmp_path / "d.npz")], "is a directory"),
        (["generate", "--states", "100000000", "-o", str(tmp_path / "x.npz")], "'n_states'"),
        (
            ["estimate", "--method", "square-deal", "--square-deal-max-entries", "1"],
            "every method was skipped",
        ),
    ]
    for argv, says in cases:
        assert main(argv) == 2, argv
        err = capsys.readouterr().err
        assert says in err, err
        assert "not iterable" not in err


def test_sizes_that_would_hang_are_refused_before_any_work(tmp_path, capsys) -> None:
    model = tmp_path / "m.npz"
    assert main(["generate", "--agents", "2", "--actions", "2", "-o", str(model)]) == 0
    capsys.readouterr()
    cases = [
        (["generate", "--agents", "1000000000", "-o", str(tmp_path / "g.npz")], "'n_agents'"),
        (
            ["generate", "--agents", "5000", "--actions", "100000", "-o", str(tmp_path / "g.npz")],
            "factor entries",
        ),
        (
            ["sample", "-m", str(model), "--burn-in", "10000000000", "-o", str(tmp_path / "s.npz")],
            "'burn_in'",
        ),
        (["estimate", "--folds", "100000", "--samples", "300", "--method", "als-mom"], "n_folds"),
    ]
    for argv, says in cases:
        assert main(argv) == 2, argv
        assert says in capsys.readouterr().err
    assert sorted(p.name for p in tmp_path.iterdir()) == ["m.npz"]
