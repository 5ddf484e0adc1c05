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

import tesseract_mb as tm
from tesseract_mb.cli import main
from tesseract_mb.estimators.files import load_model, read_model_metadata
from tesseract_mb.estimators.registry import fit_model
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
        doc = run_json(capsys, "fit", "--data", logs[ext], "--output", out, "--gamma", "0.9")
        assert doc["data"]["n_samples"] == 100_000
        assert doc["data"]["has_behaviour_prob"]
        model = load_model(out)
        got = tm.model_errors(truth, model).summary()
        for k, v in want.items():
            assert got[k] == pytest.approx(v, rel=1e-12), (ext, k)
        meta = read_model_metadata(out)
        assert meta["method"] == "als"
        assert meta["n_samples"] == 100_000
        assert meta["heldout"]["n_test"] == 10_000


def test_plan_on_the_saved_model_equals_planning_in_memory(
    capsys: pytest.CaptureFixture[str], tmp_path: Path, logs: dict[str, Path]
) -> None:
    out = tmp_path / "model.npz"
    run_json(capsys, "fit", "--data", logs["csv"], "--output", out)
    policy_file = tmp_path / "policy.csv"
    doc = run_json(capsys, "plan", "--model", out, "--gamma", "0.9", "--policy-output", policy_file)
    data = read_transitions(logs["csv"])
    from tesseract_mb.cli import _fit_stream

    in_memory = fit_model("als", data, reward_rank=2, transition_rank=2, rng=_fit_stream(0, "als"))
    res = tm.policy_iteration(in_memory, gamma=0.9)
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
    assert methods == ["als", "tabular"]
    code, out, err = run(capsys, "estimate", "--data", logs["csv"], "--method", "als,rtpm")
    assert code == 0, err
    assert "no --model, so no true errors" in out
    assert "als: held-out reward RMSE" in out
    assert "vs tabular" in out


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
