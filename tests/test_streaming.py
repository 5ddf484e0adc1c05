"""Fits of logs read a chunk at a time (issue 17): Parquet streamed in chunks, or on Dask.

The grouped estimators fit from per-(s, u) counts and sums, which are exact (double-double
scatter sums rounded once), so every partition of a log -- chunks of any size, row groups
grouped on Dask workers in any order, several files -- gives the same grouping, bit for bit,
and so the same saved model. Checked against the unchunked fit, the CSV (read whole) fit and
the per-sample held-out scores.
"""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import numpy as np
import pyarrow as pa
import pyarrow.parquet as pq
import pytest

import tesseract_mb as tm
from tesseract_mb.chunks import chunk_rows_for, open_parquet
from tesseract_mb.cli import main
from tesseract_mb.estimators.observations import Observations, group_observations
from tesseract_mb.estimators.streaming import group_split, group_split_dask, holdout_mask, split_key
from tesseract_mb.exceptions import TransitionFileError

pytestmark = pytest.mark.filterwarnings(
    "ignore::tesseract_mb.estimators.als.ConvergenceWarning",
    "ignore::tesseract_mb.estimators.model.InsufficientDataWarning",
)

N_ROWS = 60_000
ROW_GROUP = 7_000


def run(capsys: pytest.CaptureFixture[str], *argv: object) -> tuple[int, str, str]:
    try:
        code = main([str(a) for a in argv])
    except SystemExit as exc:  # argparse's usage errors
        code = exc.code
    out, err = capsys.readouterr()
    return code, out, err


def fit_json(capsys: pytest.CaptureFixture[str], *argv: object) -> dict:
    code, out, err = run(capsys, "fit", *argv, "--json", "--quiet")
    assert code == 0, err
    return json.loads(out)


def rewrite(src: Path, dst: Path, row_group: int, rows: slice | None = None) -> Path:
    """``src``'s table (or a slice of its rows) written again in row groups of ``row_group``."""
    table = pq.read_table(src)
    if rows is not None:
        table = table.slice(rows.start, rows.stop - rows.start)
    pq.write_table(table, dst, row_group_size=row_group)
    return dst


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """6 x 10^4 transitions of a 3-agent, 4-action, 3-state MMDP with Gaussian rewards and
    behaviour probabilities: as CSV, as Parquet in row groups of 7000, and as three Parquet
    files of consecutive rows."""
    d = tmp_path_factory.mktemp("stream")
    m = tm.generate_mmdp(3, 4, 3, rng=2)
    data = tm.sample_transitions(
        m, tm.uniform_policy(3, 3, 4), N_ROWS, reward_noise="gaussian", rng=3
    )
    one = tm.write_transitions(data, d / "one.parquet")
    files = {
        "data": d / "data.npz",
        "csv": tm.write_transitions(data, d / "log.csv"),
        "parquet": rewrite(one, d / "log.parquet", ROW_GROUP),
    }
    tm.write_transitions(data, files["data"])
    parts = d / "parts"
    parts.mkdir()
    for i, (a, b) in enumerate([(0, 25_000), (25_000, 31_000), (31_000, N_ROWS)]):
        rewrite(one, parts / f"part-{i}.parquet", 4_000, slice(a, b))
    files["glob"] = parts / "part-*.parquet"
    return files


def saved_arrays(path: Path) -> dict[str, np.ndarray]:
    with np.load(path, allow_pickle=False) as f:
        return {k: f[k] for k in f.files if f[k].dtype.kind in "biuf"}


def assert_same_model(a: Path, b: Path, rtol: float = 0.0) -> None:
    """Every numeric array of two saved models agrees to ``rtol`` (default 0: equal, which
    is more than the issue's 1e-9); metadata strings, which name the files and carry
    timings, are not compared."""
    x, y = saved_arrays(a), saved_arrays(b)
    assert x.keys() == y.keys()
    assert len(x) >= 3
    for key in x:
        np.testing.assert_allclose(x[key], y[key], rtol=rtol, atol=0, err_msg=key)


def same_grouping(a: Observations, b: Observations) -> None:
    assert (a.n_states, a.shape, a.n_samples) == (b.n_states, b.shape, b.n_samples)
    for sa, sb in zip(a.states, b.states, strict=True):
        for name in ("coords", "counts", "next_counts", "reward_sum", "reward_sq_sum"):
            np.testing.assert_array_equal(getattr(sa, name), getattr(sb, name), err_msg=name)
        for name in ("inv_prob_sum", "reward_ipw_sum", "next_ipw_sum"):
            np.testing.assert_array_equal(getattr(sa, name), getattr(sb, name), err_msg=name)


ALS = ["--method", "als", "--reward-rank", "2", "--transition-rank", "2"]


@pytest.mark.parametrize("method", [["--method", "tabular"], ALS, ["--method", "rtpm"]])
def test_chunked_fit_saves_the_unchunked_model(capsys, tmp_path, logs, method) -> None:
    """The issue's test: ``fit --chunk-rows 20000`` and an unchunked fit of one Parquet file."""
    whole = fit_json(capsys, "-d", logs["parquet"], "-o", tmp_path / "whole.npz", *method)
    cut = fit_json(
        capsys, "-d", logs["parquet"], "-o", tmp_path / "cut.npz", *method, "--chunk-rows", "20000"
    )
    assert (whole["data"]["chunks"], cut["data"]["chunks"]) == (1, 3)
    assert whole["data"]["distinct_pairs"] == cut["data"]["distinct_pairs"] > 0
    same_scores(whole["heldout"], cut["heldout"])
    assert_same_model(tmp_path / "whole.npz", tmp_path / "cut.npz")


@pytest.mark.parametrize(("method", "ipw"), [("tabular", False), ("als", False), ("rtpm", True)])
def test_fit_groups_the_importance_weighted_sums_for_rtpm_only(
    capsys, tmp_path, logs, monkeypatch, method, ipw
) -> None:
    """The grouping a fit makes, streamed or read whole, keeps the importance-weighted sums
    exactly when the method uses them."""
    from tesseract_mb.estimators import streaming

    seen: list[bool] = []
    real = streaming.group_observations

    def spy(data, *, ipw):
        seen.append(ipw)
        return real(data, ipw=ipw)

    monkeypatch.setattr(streaming, "group_observations", spy)
    for data in (logs["parquet"], logs["csv"]):
        fit_json(capsys, "-d", data, "-o", tmp_path / "m.npz", "--method", method, *ALS[2:])
    assert seen
    assert set(seen) == {ipw}


def same_scores(a: dict, b: dict) -> None:
    """Two held-out reports agree: the split's sizes exactly, the scores to 1e-12 (their
    seconds differ)."""
    assert (a["n_train"], a["n_test"]) == (b["n_train"], b["n_test"])
    assert [m["method"] for m in a["metrics"]] == [m["method"] for m in b["metrics"]]
    for ma, mb in zip(a["metrics"], b["metrics"], strict=True):
        for k in ("reward_rmse", "next_state_loglik", "next_state_tv"):
            assert ma[k] == pytest.approx(mb[k], rel=1e-12), k


def test_csv_npz_glob_and_odd_chunks_fit_the_parquet_model(capsys, tmp_path, logs) -> None:
    """A log read whole (CSV, .npz), the same rows in three files (a glob), and chunks that
    cut row groups (1234 rows) all save the model of the Parquet file: the hash split of a
    row depends only on its place in the log."""
    ref = tmp_path / "ref.npz"
    doc = fit_json(capsys, "-d", logs["parquet"], "-o", ref, *ALS)
    n_test = doc["heldout"]["n_test"]
    assert n_test == int(holdout_mask(np.arange(N_ROWS), 0.1, split_key(0)).sum())
    for name, extra in [
        ("csv", []),
        ("data", []),
        ("glob", ["--chunk-rows", "5000"]),
        ("parquet", ["--chunk-rows", "1234"]),
    ]:
        out = tmp_path / f"{name}.npz"
        other = fit_json(capsys, "-d", logs[name], "-o", out, *ALS, *extra)
        assert other["heldout"]["n_test"] == n_test, name
        assert_same_model(out, ref)
        if name == "glob":
            assert (other["data"]["files"], other["data"]["n_samples"]) == (3, N_ROWS)


def test_another_seed_holds_out_other_rows(capsys, tmp_path, logs) -> None:
    a = fit_json(capsys, "-d", logs["parquet"], "-o", tmp_path / "a.npz", "--method", "tabular")
    b = fit_json(
        capsys, "-d", logs["parquet"], "-o", tmp_path / "b.npz", "--method", "tabular",
        "--seed", "1",
    )  # fmt: skip
    ra = a["heldout"]["metrics"][0]["reward_rmse"]
    assert ra != b["heldout"]["metrics"][0]["reward_rmse"]
    # the refit on all rows is the same whichever rows were held out
    assert_same_model(tmp_path / "a.npz", tmp_path / "b.npz", rtol=0)


def test_a_pass_spilling_its_merges_groups_as_one_in_memory(logs, tmp_path) -> None:
    """Merges above the threshold go to files, their inputs' files removed; the result is
    the in-memory pass's grouping, read back from files."""
    from tesseract_mb.estimators.stored import Spiller, StoredStateObservations

    data = tm.read_transitions(logs["data"])
    key = split_key(3)
    idx = np.arange(data.n_samples)
    pieces = [(a, data.subset((idx >= a) & (idx < a + 4_000))) for a in range(0, idx.size, 4_000)]
    want = group_split(pieces, 0.2, key)
    spiller = Spiller(tmp_path, threshold=20)
    got = group_split(pieces, 0.2, key, spiller=spiller)
    for part, ref in ((got.train, want.train), (got.test, want.test)):
        assert all(isinstance(st, StoredStateObservations) for st in part.states)
        same_grouping(part, ref)
    kept = {st._dir.parent for st in (*got.train.states, *got.test.states)}
    assert {p for p in tmp_path.iterdir()} == kept  # every merged-away part was removed
    assert spiller._made > len(kept)  # intermediate merges were written


def test_fit_spilling_every_merge_saves_the_same_model(capsys, tmp_path, logs, monkeypatch):
    import tesseract_mb.estimators.stored as stored

    args = ("-d", logs["parquet"], *ALS, "--chunk-rows", "5000")
    whole = fit_json(capsys, *args, "-o", tmp_path / "a.npz")
    monkeypatch.setattr(stored, "SPILL_PAIRS", 100)
    spilled = fit_json(capsys, *args, "-o", tmp_path / "b.npz")
    same_scores(whole["heldout"], spilled["heldout"])
    assert_same_model(tmp_path / "a.npz", tmp_path / "b.npz", rtol=0)


@pytest.mark.parametrize("cuts", [[], [1], [9_999, 10_000], [3, 500, 31_000, 59_999]])
def test_group_split_is_the_same_for_any_chunking(logs, cuts) -> None:
    data = tm.read_transitions(logs["data"])
    key = split_key(7)
    whole = group_split([(0, data)], 0.25, key)
    idx = np.arange(data.n_samples)
    bounds = [0, *cuts, data.n_samples]
    spans = zip(bounds[:-1], bounds[1:], strict=True)
    pieces = [(a, data.subset((idx >= a) & (idx < b))) for a, b in spans]
    # any order of the chunks: a chunk's rows are placed by its offset, not its turn
    cut = group_split(pieces[::-1], 0.25, key)
    assert cut.n_chunks == len(pieces)
    same_grouping(cut.train, whole.train)
    same_grouping(cut.test, whole.test)
    same_grouping(cut.all, group_observations(data))
    mask = holdout_mask(idx, 0.25, key)
    same_grouping(whole.test, group_observations(data.subset(mask)))


def test_holdout_mask_is_a_fixed_hash_of_the_row() -> None:
    rows = np.arange(200_000)
    m = holdout_mask(rows, 0.1, split_key(0))
    assert abs(m.mean() - 0.1) < 0.003
    np.testing.assert_array_equal(holdout_mask(rows[5:9], 0.1, split_key(0)), m[5:9])
    assert not np.array_equal(holdout_mask(rows, 0.1, split_key(1)), m)
    assert not holdout_mask(rows, 0.0, split_key(0)).any()
    # nested: a row held out at 10 % is held out at 20 %
    assert holdout_mask(rows, 0.2, split_key(0))[m].all()


def test_score_heldout_on_groupings_equals_the_per_sample_scores(logs) -> None:
    data = tm.read_transitions(logs["data"])
    mask = holdout_mask(np.arange(data.n_samples), 0.2, split_key(3))
    train, test = data.subset(~mask), data.subset(mask)
    methods = ["tabular", "rtpm", "als"]
    kw = {"holdout": 0.2, "reward_rank": 2, "transition_rank": 2, "rng": 5}
    per = tm.score_heldout(train, test, methods, **kw)
    grouped = tm.score_heldout(group_observations(train), group_observations(test), methods, **kw)
    sizes = (train.n_samples, test.n_samples)
    assert (per.n_train, per.n_test) == (grouped.n_train, grouped.n_test) == sizes
    for a, b in zip(per.metrics, grouped.metrics, strict=True):
        assert a.method == b.method
        for k in ("reward_rmse", "next_state_loglik", "next_state_tv", "clipped_fraction"):
            assert getattr(a, k) == pytest.approx(getattr(b, k), rel=1e-12, abs=1e-15), (a, k)


def test_chunks_never_exceed_chunk_rows_and_name_the_file_row(tmp_path, logs) -> None:
    src = open_parquet(logs["parquet"])
    sizes = [chunk.n_samples for _, chunk in src.datasets(5_000)]
    assert max(sizes) <= 5_000
    assert sum(sizes) == N_ROWS
    offsets = [o for o, _ in src.datasets(5_000)]
    assert offsets == list(np.cumsum([0, *sizes[:-1]]))
    # the default chunk shrinks with the columns and never goes below one row
    assert chunk_rows_for(10) > chunk_rows_for(20) >= 1
    assert chunk_rows_for(10, budget=1) == 1
    # a bad state in the second chunk (row 25001 of the file, 1-based) of the second file
    table = pq.read_table(logs["parquet"])
    states = table.column("state").to_numpy().copy()
    states[25_000] = 7
    bad = table.set_column(table.schema.get_field_index("state"), "state", pa.array(states))
    pq.write_table(bad, tmp_path / "b-bad.parquet", row_group_size=ROW_GROUP)
    rewrite(logs["parquet"], tmp_path / "a-good.parquet", ROW_GROUP)
    src = open_parquet(tmp_path / "*.parquet", n_states=3, n_actions=4)  # no inferring pass
    assert src.n_rows == 2 * N_ROWS
    with pytest.raises(TransitionFileError, match=r"b-bad\.parquet.*row 25001") as info:
        for _ in src.datasets(20_000):
            pass
    assert "state" in str(info.value)


@pytest.mark.parametrize(
    ("extra", "fragment"),
    [
        (["--chunk-rows", "100", "-d", "{csv}"], "the data are not Parquet"),
        (["--workers", "2", "-d", "{csv}"], "the data are not Parquet"),
        (["--chunk-rows", "100", "-d", "{parquet}", "--method", "als-mom"], "needs the samples"),
        (["--scheduler", "tcp://127.0.0.1:1", "--workers", "2", "-d", "{parquet}"], "not both"),
        (["--chunk-rows", "0", "-d", "{parquet}"], "--chunk-rows"),
        (["-d", "{glob}", "--method", "als-mom"], "several files"),
        (["-d", "{tmp}/none-*.parquet"], "none-"),
    ],
)
def test_stream_options_refused_cleanly(capsys, tmp_path, logs, extra, fragment) -> None:
    before = set(tmp_path.rglob("*"))
    fill = {"csv": logs["csv"], "parquet": logs["parquet"], "glob": logs["glob"], "tmp": tmp_path}
    argv = [a.format(**fill) for a in extra]
    code, out, err = run(capsys, "fit", "-o", tmp_path / "m.npz", "--quiet", *argv)
    assert code == 2, (argv, out, err)
    assert fragment in err
    assert "Traceback" not in err
    assert set(tmp_path.rglob("*")) == before


def test_scheduler_that_does_not_answer_is_one_line(capsys, tmp_path, logs, monkeypatch) -> None:
    from tesseract_mb.cli import _fit_data

    monkeypatch.setattr(_fit_data, "SCHEDULER_TIMEOUT", 1.0)
    code, _, err = run(
        capsys, "fit", "-d", logs["parquet"], "-o", tmp_path / "m.npz", "--quiet",
        "--method", "tabular", "--scheduler", "tcp://127.0.0.1:9",
    )  # fmt: skip
    assert code == 2
    assert "no Dask scheduler answered" in err
    assert not (tmp_path / "m.npz").exists()


@pytest.fixture(scope="module")
def cluster():
    distributed = pytest.importorskip("distributed")
    import logging

    with (
        distributed.LocalCluster(
            n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None,
            silence_logs=logging.ERROR,
        ) as c,
        distributed.Client(c) as client,
    ):  # fmt: skip
        yield c, client


@pytest.mark.xdist_group("dask-cluster")  # one xdist worker, so the cluster starts once
def test_dask_fit_saves_the_streamed_model(capsys, tmp_path, logs, cluster) -> None:
    """``fit --scheduler`` on a running 2-worker cluster, of the three-file glob (12 row
    groups): the model and the scores of the streamed fit of the single file."""
    c, _ = cluster
    ref = fit_json(capsys, "-d", logs["parquet"], "-o", tmp_path / "ref.npz", *ALS)
    doc = fit_json(
        capsys, "-d", logs["glob"], "-o", tmp_path / "dask.npz", *ALS, "--scheduler",
        c.scheduler_address,
    )  # fmt: skip
    assert doc["data"]["chunks"] == 7 + 2 + 8  # row groups of 4000: 25000, 6000, 29000 rows
    same_scores(ref["heldout"], doc["heldout"])
    assert_same_model(tmp_path / "dask.npz", tmp_path / "ref.npz")


@pytest.mark.xdist_group("dask-cluster")
def test_dask_grouping_survives_a_lost_worker(logs, cluster) -> None:
    """A worker killed while it runs a task: Dask reruns that task on the other (or the
    restarted) worker, and the grouping is the one `group_split` gives."""
    _, client = cluster
    src = open_parquet(logs["parquet"])
    want = group_split(src.datasets(10_000), 0.1, split_key(4))
    pids = client.run(os.getpid)
    killed: list[tuple[str, tuple[str, ...]]] = []

    def kill_once(rows: int) -> None:
        if killed:
            return
        busy = {w: keys for w, keys in client.processing().items() if keys}
        if busy:  # a worker in the middle of a task: that task must be rerun
            worker, keys = next(iter(busy.items()))
            os.kill(pids[worker], signal.SIGKILL)
            killed.append((worker, tuple(keys)))

    try:
        got = group_split_dask(
            src, client, 0.1, split_key(4), tasks_per_worker=4, progress=kill_once
        )
    finally:
        client.wait_for_workers(2, timeout=60)
    assert killed, "no worker was running a task when the first run arrived"
    assert all(k.startswith("_batch_split") for k in killed[0][1])
    same_grouping(got.train, want.train)
    same_grouping(got.test, want.test)
