"""Bring your own data, end to end through the command line (in-process).

A researcher's transitions arrive as CSV or Parquet with no model; ``fit`` judges the fit on
held-out transitions and saves it; ``plan`` plans on the saved file; ``estimate --data``
without a model gives the held-out report; ``import`` brings a dense model in. The hidden
truth is used only to check that the fit from a file is the fit ``estimate`` makes.
"""

from __future__ import annotations

import csv
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

import tesseract_mb as tm
from tesseract_mb.cli import main
from tesseract_mb.estimators.files import load_model, read_model_metadata
from tesseract_mb.estimators.registry import fit_model
from tesseract_mb.estimators.streaming import holdout_mask, split_key
from tesseract_mb.logs import read_transitions
from tesseract_mb.theory import dense_model

pytestmark = pytest.mark.filterwarnings(
    "ignore::tesseract_mb.estimators.als.ConvergenceWarning",
    "ignore::tesseract_mb.estimators.model.InsufficientDataWarning",
)


def run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    code = main([str(a) for a in argv])
    out, err = capsys.readouterr()
    return code, out, err


def run_json(capsys: pytest.CaptureFixture[str], *argv: str) -> dict:
    code, out, err = run(capsys, *argv, "--json")
    assert code == 0, err
    return json.loads(out)


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A hidden MMDP and 10^5 transitions from it, as .npz, CSV and Parquet."""
    d = tmp_path_factory.mktemp("logs")
    truth = d / "truth.npz"
    assert (
        main(
            [
                "generate",
                "--agents",
                "3",
                "--actions",
                "4",
                "--states",
                "2",
                "-o",
                str(truth),
                "--quiet",
            ]
        )
        == 0
    )
    files = {"truth": truth}
    for ext in ("npz", "csv", "parquet"):
        files[ext] = d / f"logs.{ext}"
        argv = [
            "sample",
            "-m",
            str(truth),
            "--samples",
            "100000",
            "--reward-noise",
            "gaussian",
            "-o",
            str(files[ext]),
            "--seed",
            "5",
            "--quiet",
        ]
        assert main(argv) == 0
    return files


def test_fit_from_csv_and_parquet_equals_estimate(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, logs: dict[str, Path]
) -> None:
    # The round trip: the fitted model's errors against the hidden truth equal
    # those of `estimate` on the same data, whichever file the data came from.
    ref = run_json(capsys, "estimate", "-m", logs["truth"], "-d", logs["npz"], "--method", "als")
    want = {k: ref["results"][0][k] for k in ("reward_error", "transition_error", "epsilon")}
    truth = tm.load_mmdp(logs["truth"])
    for ext in ("csv", "parquet"):
        out = tmp_path / f"model-{ext}.npz"
        doc = run_json(
            capsys, "fit", "--data", logs[ext], "--output", out, "--gamma", "0.9",
            "--reward-rank", "2", "--transition-rank", "2",
        )  # fmt: skip
        assert doc["data"]["n_samples"] == 100_000
        assert doc["data"]["has_behaviour_prob"]
        model = load_model(out)
        got = tm.model_errors(truth, model).summary()
        for k, v in want.items():
            assert got[k] == pytest.approx(v, rel=1e-12), (ext, k)
        meta = read_model_metadata(out)
        assert meta["method"] == "als"
        assert meta["n_samples"] == 100_000
        # fit's split: row t held out when the hash of (seed 0, t) falls below 0.1
        n_test = int(holdout_mask(np.arange(100_000), 0.1, split_key(0)).sum())
        assert abs(n_test - 10_000) < 400  # the hash is uniform: binomial sd 95
        assert meta["heldout"]["n_test"] == n_test
        assert meta["heldout"]["n_train"] == 100_000 - n_test


def test_plan_on_the_saved_model_equals_planning_in_memory(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, logs: dict[str, Path]
) -> None:
    out = tmp_path / "model.npz"
    run_json(capsys, "fit", "--data", logs["csv"], "--output", out)
    policy_file = tmp_path / "policy.csv"
    doc = run_json(capsys, "plan", "--model", out, "--gamma", "0.9", "--policy-output", policy_file)
    data = read_transitions(logs["csv"])
    from tesseract_mb.cli import _fit_stream

    # fit's default ranks with als: chosen from data
    in_memory = fit_model(
        "als", data, reward_rank="auto", transition_rank="auto", rng=_fit_stream(0, "als")
    )
    plan_rng = np.random.default_rng(np.random.SeedSequence(0).spawn(3)[2])  # plan's stream
    res = tm.policy_iteration(in_memory, gamma=0.9, rng=plan_rng)
    assert doc["policy_iteration"]["actions"] == res.actions.tolist()
    np.testing.assert_allclose(doc["policy_iteration"]["values"], res.evaluation.v, rtol=1e-12)
    with policy_file.open() as fh:
        rows = list(csv.DictReader(fh))
    assert [[int(r[f"action_{i}"]) for i in range(3)] for r in rows] == res.actions.tolist()
    npz = tmp_path / "policy.npz"
    run_json(capsys, "plan", "--model", out, "--gamma", "0.9", "--policy-output", npz)
    with np.load(npz, allow_pickle=False) as z:
        np.testing.assert_array_equal(z["actions"], res.actions)
        np.testing.assert_array_equal(z["policy"], res.policy)
    # the greedy policy of the fit is good under the truth too (the data are plentiful)
    truth = tm.load_mmdp(logs["truth"])
    best = tm.policy_iteration(truth).evaluation.v
    got = tm.evaluate_policy(truth, res.policy).v
    assert np.all(got >= best - 0.05 * np.abs(best))


def test_fit_without_gamma_needs_one_to_plan(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, logs: dict[str, Path]
) -> None:
    out = tmp_path / "m.npz"
    code, text, err = run(capsys, "fit", "--data", logs["csv"], "-o", out, "--method", "tabular")
    assert code == 0, err
    assert "wrote" in text
    assert "--gamma 0.9" in text  # how to plan on it
    code, _, err = run(capsys, "plan", "--model", out)
    assert code == 2
    assert "fitted without a discount: give --gamma" in err
    code, _, err = run(capsys, "plan", "--model", out, "--gamma", "0.5", "--no-improve")
    assert code == 0, err


def test_estimate_data_without_model_reports_heldout(
    capsys: pytest.CaptureFixture[str], logs: dict[str, Path]
) -> None:
    doc = run_json(capsys, "estimate", "--data", logs["parquet"], "--method", "als,tabular")
    methods = [m["method"] for m in doc["heldout"]["metrics"]]
    assert methods == ["als", "tabular", "baseline"]
    code, out, err = run(capsys, "estimate", "--data", logs["csv"], "--method", "als,rtpm")
    assert code == 0, err
    assert "no --model, so no true errors" in out
    assert "als: held-out reward RMSE" in out
    assert "vs the baseline" in out


def test_fit_reads_other_column_names_and_per_agent_counts(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    rng = np.random.default_rng(0)
    n = 4000
    rows = {
        "obs": rng.integers(0, 3, n),
        "a": rng.integers(0, 2, n),
        "b": rng.integers(0, 5, n),
        "r": rng.random(n),
        "obs_next": rng.integers(0, 3, n),
        "note": ["x"] * n,
    }
    path = tmp_path / "mine.csv"
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(rows)
        w.writerows(zip(*rows.values(), strict=True))
    out = tmp_path / "m.npz"
    cols = "state=obs,next_state=obs_next,reward=r,action_0=a,action_1=b"
    doc = run_json(
        capsys,
        "fit",
        "-d",
        path,
        "-o",
        out,
        "--columns",
        cols,
        "--method",
        "als",
        "--reward-rank",
        "1",
        "--transition-rank",
        "1",
    )
    assert doc["data"]["action_counts"] == [2, 5]
    assert doc["data"]["has_behaviour_prob"] is False
    assert tuple(load_model(out).action_shape) == (2, 5)
    code, _, err = run(
        capsys, "fit", "-d", path, "-o", tmp_path / "x.npz", "--method", "rtpm", "--columns", cols
    )
    assert code == 2
    assert "no behaviour probabilities" in err
    assert not (tmp_path / "x.npz").exists()


@pytest.mark.parametrize(
    ("argv", "fragment"),
    [
        (["fit", "-d", "{csv}", "-o", "{tmp}/no/dir/m.npz"], "does not exist"),
        (["fit", "-d", "{tmp}/none.csv", "-o", "{tmp}/m.npz"], "none.csv"),
        (["fit", "-d", "{csv}", "-o", "{tmp}/m.npz", "--folds", "4"], "--folds: not used"),
        (["fit", "-d", "{csv}", "-o", "{tmp}/m.npz", "--columns", "state"], "columns"),
        (["fit", "-d", "{csv}", "-o", "{tmp}/m.npz", "--n-actions", "2"], "n_actions"),
        (["plan", "--model", "{csv}"], "not a tesseract-mb"),
        (["run", "--model", "{model}"], "needs an MMDP"),
        (["import", "--rewards", "{tmp}/r.txt", "--transitions", "{tmp}/p.npy"], ".npy"),
        (["estimate", "-d", "{csv}", "--fold-mode", "chains", "--method", "als"], "not used"),
    ],
)
def test_bad_own_data_input_is_one_line_and_writes_nothing(
    capsys: pytest.CaptureFixture[str],
    tmp_path: Path,
    logs: dict[str, Path],
    argv: list[str],
    fragment: str,
) -> None:
    model = tmp_path / "model.npz"
    if "{model}" in " ".join(argv):
        run_json(capsys, "fit", "-d", logs["csv"], "-o", model, "--method", "tabular")
    before = set(tmp_path.rglob("*"))
    filled = [a.format(csv=logs["csv"], tmp=tmp_path, model=model) for a in argv]
    code, out, err = run(capsys, *filled)
    assert code == 2, (filled, out)
    assert fragment in err
    assert "Traceback" not in err
    assert len(err.strip().splitlines()) == 1
    assert set(tmp_path.rglob("*")) == before


def test_import_dense_model(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    m = tm.generate_mmdp(3, 3, 2, rng=4)
    r, p = dense_model(m)
    np.save(tmp_path / "R.npy", r)
    np.save(tmp_path / "P.npy", p)
    out = tmp_path / "imported.npz"
    doc = run_json(
        capsys,
        "import",
        "--rewards",
        tmp_path / "R.npy",
        "--transitions",
        tmp_path / "P.npy",
        "--actions",
        "3,3,3",
        "-o",
        out,
    )
    assert doc["import"]["layout"] == "tensor"
    assert doc["import"]["certified_minimal"]
    back = tm.load_mmdp(out)
    np.testing.assert_allclose(dense_model(back)[1], p, atol=1e-12)
    # mdptoolbox layout with a flat joint action, rewards outside [0, 1]
    flat_p = np.transpose(p.reshape(2, 27, 2), (1, 0, 2))
    flat_r = 5.0 * r.reshape(2, 27) - 1.0
    np.save(tmp_path / "Pa.npy", flat_p)
    np.save(tmp_path / "Ra.npy", flat_r)
    code, _, err = run(
        capsys,
        "import",
        "--rewards",
        tmp_path / "Ra.npy",
        "--transitions",
        tmp_path / "Pa.npy",
        "--actions",
        "3,3,3",
        "-o",
        tmp_path / "t.npz",
    )
    assert code == 2
    assert "--rescale-rewards" in err
    doc = run_json(
        capsys,
        "import",
        "--rewards",
        tmp_path / "Ra.npy",
        "--transitions",
        tmp_path / "Pa.npy",
        "--actions",
        "3,3,3",
        "-o",
        tmp_path / "t.npz",
        "--rescale-rewards",
    )
    assert doc["import"]["layout"] == "mdptoolbox"
    a = tm.policy_iteration(tm.load_mmdp(tmp_path / "t.npz")).actions
    b = tm.policy_iteration(back).actions
    np.testing.assert_array_equal(a, b)


def test_fit_reports_the_options_it_saves(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, logs: dict[str, Path]
) -> None:
    # The held-out row of the method is the method with the options it is saved with; the
    # baseline stays the baseline whatever options the method takes.
    out = tmp_path / "tab.npz"
    doc = run_json(
        capsys, "fit", "-d", logs["csv"], "-o", out, "--method", "tabular", "--reward-fill", "mean"
    )
    rows = {m["method"]: m for m in doc["heldout"]["metrics"]}
    assert set(rows) == {"tabular", "baseline"}
    from tesseract_mb.cli import _report_stream

    data = read_transitions(logs["csv"])
    test = holdout_mask(np.arange(data.n_samples), 0.1, split_key(0))
    ref = tm.score_heldout(
        data.subset(~test), data.subset(test), ["tabular"], holdout=0.1,
        options={"tabular": {"reward_fill": "mean"}}, rng=_report_stream(0),
    )  # fmt: skip
    # fit scores from the grouped split, the reference sample by sample: the same to rounding
    assert rows["tabular"]["reward_rmse"] == pytest.approx(
        ref.get("tabular").reward_rmse, rel=1e-12
    )
    assert rows["tabular"]["next_state_loglik"] == pytest.approx(
        ref.get("tabular").next_state_loglik, rel=1e-12
    )
    assert read_model_metadata(out)["options"] == {"reward_fill": "mean"}
    saved = load_model(out)
    s0 = data.states == 0
    assert saved.reward_tables[0].fill[0] == pytest.approx(data.rewards[s0].mean(), rel=1e-12)
    zero = run_json(
        capsys, "fit", "-d", logs["csv"], "-o", tmp_path / "z.npz", "--method", "tabular"
    )
    zrows = {m["method"]: m for m in zero["heldout"]["metrics"]}

    def scores(row: dict) -> dict:
        return {k: v for k, v in row.items() if k != "fit_seconds"}

    assert scores(zrows["baseline"]) == scores(rows["baseline"])
    assert read_model_metadata(tmp_path / "z.npz")["options"] == {}


def test_fit_and_plan_at_ten_agents_never_densify(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    # 10^10 joint actions: ALS and tabular fits from a CSV, planned on, in CP / sparse form.
    m = tmp_path / "m.npz"
    d = tmp_path / "d.csv"
    assert (
        main(
            [
                "generate",
                "--agents",
                "10",
                "--actions",
                "10",
                "--states",
                "2",
                "-o",
                str(m),
                "--quiet",
            ]
        )
        == 0
    )
    assert main(["sample", "-m", str(m), "--samples", "4000", "-o", str(d), "--quiet"]) == 0
    capsys.readouterr()
    for method in ("als", "tabular"):
        out = tmp_path / f"{method}.npz"
        run_json(capsys, "fit", "-d", d, "-o", out, "--method", method, "--gamma", "0.9")
        doc = run_json(capsys, "plan", "-m", out)
        assert not doc["policy_iteration"]["exact_greedy"]
        assert len(doc["policy_iteration"]["actions"][0]) == 10
    code, _, err = run(capsys, "plan", "-m", tmp_path / "tabular.npz", "--rank", "2")
    assert code == 2
    assert "refused above 4096" in err


def test_single_agent_logs_and_flat_arrays(
    capsys: pytest.CaptureFixture[str], tmp_path: Path
) -> None:
    rng = np.random.default_rng(1)
    n = 600
    path = tmp_path / "one.csv"
    with path.open("w", newline="") as fh:
        w = csv.writer(fh)
        w.writerow(["state", "action_0", "reward", "next_state"])
        w.writerows(
            zip(
                rng.integers(0, 3, n),
                rng.integers(0, 4, n),
                rng.random(n),
                rng.integers(0, 3, n),
                strict=True,
            )
        )
    code, out, err = run(capsys, "estimate", "-d", path)
    assert code == 0, err
    assert "square-deal skipped: a square unfolding needs at least two agents" in out
    code, _, err = run(
        capsys, "fit", "-d", path, "-o", tmp_path / "sd.npz", "--method", "square-deal"
    )
    assert code == 2
    assert "square-deal cannot run" in err
    np.save(tmp_path / "p1.npy", np.ones(4) / 4)
    np.save(tmp_path / "r1.npy", np.zeros(4))
    code, _, err = run(
        capsys,
        "import",
        "--rewards",
        tmp_path / "r1.npy",
        "--transitions",
        tmp_path / "p1.npy",
        "--actions",
        "2,2",
        "--layout",
        "mdptoolbox",
        "-o",
        tmp_path / "x.npz",
    )
    assert code == 2
    assert "next state as its last axis" in err or "(A, S, S)" in err
    code, _, err = run(capsys, "fit", "-d", path, "-o", path)  # the log itself
    assert code == 2
    assert "is also an input" in err
    assert path.read_text().startswith("state,action_0")


def test_stray_label_is_refused_before_any_allocation(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, logs: dict[str, Path]
) -> None:
    text = logs["csv"].read_text().splitlines()
    text.append("0,1000000000,0,0,0,1,1,0.01")  # state, action_0.., reward, next, episode, prob
    bad = tmp_path / "stray.csv"
    bad.write_text("\n".join(text) + "\n")
    code, _, err = run(capsys, "fit", "-d", bad, "-o", tmp_path / "x.npz")
    assert code == 2
    assert "would size every model array" in err
    assert not (tmp_path / "x.npz").exists()


CORRUPTIONS = ("nan-reward", "negative-action", "fraction-state", "ragged", "text", "no-column")


@settings(max_examples=24, deadline=None, derandomize=True)
@given(kind=st.sampled_from(CORRUPTIONS), row=st.integers(0, 19), seed=st.integers(0, 10**6))
def test_corrupt_logs_through_the_cli_are_one_line_and_write_nothing(
    kind: str, row: int, seed: int
) -> None:
    import contextlib
    import io
    import tempfile

    rng = np.random.default_rng(seed)
    header = ["state", "action_0", "action_1", "reward", "next_state"]
    rows = [
        [
            str(rng.integers(0, 3)),
            str(rng.integers(0, 4)),
            str(rng.integers(0, 2)),
            repr(float(rng.random())),
            str(rng.integers(0, 3)),
        ]
        for _ in range(20)
    ]
    col = {"nan-reward": 3, "negative-action": 1, "fraction-state": 0, "text": 4}.get(kind)
    value = {
        "nan-reward": "nan",
        "negative-action": "-2",
        "fraction-state": "1.5",
        "text": "abc",
    }.get(kind)
    if col is not None:
        rows[row][col] = str(value)
    elif kind == "ragged":
        rows[row] = rows[row][:-1]
    else:
        header[3] = "r"
    with tempfile.TemporaryDirectory() as tmp:
        path = Path(tmp) / "log.csv"
        path.write_text("\n".join(",".join(r) for r in [header, *rows]) + "\n")
        out = Path(tmp) / "model.npz"
        err = io.StringIO()
        with contextlib.redirect_stderr(err), contextlib.redirect_stdout(io.StringIO()):
            code = main(["fit", "-d", str(path), "-o", str(out)])
        assert code == 2, kind
        lines = err.getvalue().strip().splitlines()
        assert len(lines) == 1, lines
        assert "log.csv" in lines[0]
        if kind != "no-column":
            assert f"row {row + 1}" in lines[0], (kind, lines[0])
        assert sorted(p.name for p in Path(tmp).iterdir()) == ["log.csv"]


def test_fit_chooses_ranks_only_where_the_method_can(logs, tmp_path, capsys) -> None:
    from tesseract_mb.estimators.registry import chooses_ranks

    assert chooses_ranks("als")
    assert chooses_ranks("als", {"structure": "per-state"})
    assert not chooses_ranks("als", {"structure": "joint"})
    assert not chooses_ranks("als", {"structure": "auto"})
    assert not chooses_ranks("tabular")
    assert not chooses_ranks("als-mom")
    # A joint fit takes int ranks: without ranks, fit uses the fixed default instead of
    # failing on "auto" (it named an internal parameter of fit_joint_model before).
    out = tmp_path / "joint.npz"
    code, _, err = run(
        capsys, "fit", "-d", logs["npz"], "-o", out, "--fit-structure", "joint", "--quiet"
    )
    assert code == 0, err
    assert load_model(out).n_states == 2
    # Ranks auto given explicitly with a joint fit: refused, naming the structure.
    code, _, err = run(
        capsys, "fit", "-d", logs["npz"], "-o", tmp_path / "x.npz", "--fit-structure", "joint",
        "--reward-rank", "auto", "--transition-rank", "auto",
    )  # fmt: skip
    assert code == 2, err
    assert "structure='joint'" in err, err
    assert not (tmp_path / "x.npz").exists()
