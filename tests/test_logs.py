"""Logged transitions on disk (``tesseract_mb.logs``): CSV, Parquet and ``.npz``.

Round trips compare every field exactly (floats bit for bit). Error paths assert the message:
the file, the 1-based data row (and for CSV the line), the column and what is allowed. The
property tests write random valid tables with pandas and read them back, and corrupt one
cell, row or column of a valid table at random: the reader must raise `TransitionFileError`
naming exactly that row and column, never another exception, and write nothing.
"""

from __future__ import annotations

import gzip
import os
import pickle
import re
import string
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from tesseract_mb import Dataset, generate_mmdp, load_dataset, sample_transitions, uniform_policy
from tesseract_mb.logs import (
    CANONICAL,
    FORMATS,
    TransitionFileError,
    parse_columns,
    read_transitions,
    transition_format,
    write_transitions,
)

pd = pytest.importorskip("pandas")
pa = pytest.importorskip("pyarrow")
pq = pytest.importorskip("pyarrow.parquet")

HEADER = "state,action_0,action_1,reward,next_state\n"


def sampled(noise: str = "gaussian", n: int = 500) -> Dataset:
    mmdp = generate_mmdp(3, 4, 2, rng=0)
    return sample_transitions(mmdp, uniform_policy(2, 3, 4), n, reward_noise=noise, rng=1)


def assert_same(back: Dataset, d: Dataset) -> None:
    np.testing.assert_array_equal(back.states, d.states)
    np.testing.assert_array_equal(back.actions, d.actions)
    np.testing.assert_array_equal(back.next_states, d.next_states)
    np.testing.assert_array_equal(back.chain, d.chain)
    # Bit for bit: -0.0, subnormals and the last digit of every double survive.
    np.testing.assert_array_equal(back.rewards.view(np.int64), d.rewards.view(np.int64))
    np.testing.assert_array_equal(back.behaviour_prob, d.behaviour_prob)
    assert (back.n_states, back.action_shape) == (d.n_states, d.action_shape)


def write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def expect(path: Path, *parts: str) -> str:
    """A regex matching a message that contains the file name and every part, in order."""
    return re.escape(repr(str(path))) + "".join(".*" + re.escape(p) for p in parts)


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("suffix", [".csv", ".csv.gz", ".parquet", ".pq"])
@pytest.mark.parametrize("noise", ["gaussian", "bernoulli"])
def test_round_trip_exact(tmp_path: Path, suffix: str, noise: str) -> None:
    d = sampled(noise)
    assert d.has_behaviour_prob
    out = write_transitions(d, tmp_path / f"log{suffix}")
    assert out == tmp_path / f"log{suffix}"
    assert sorted(p.name for p in tmp_path.iterdir()) == [out.name]  # no temporary file left
    assert_same(read_transitions(out), d)
    back = read_transitions(out, n_states=d.n_states, n_actions=d.action_shape)
    assert_same(back, d)
    assert back.reward_noise == "unknown"
    assert back.policy_index.tolist() == [-1] * d.n_samples


def test_round_trip_csv_layout_and_pandas(tmp_path: Path) -> None:
    """The CSV is plain (unquoted header, canonical order) and pandas reads the same doubles."""
    d = sampled()
    out = write_transitions(d, tmp_path / "log.csv")
    lines = out.read_text().splitlines()
    assert lines[0] == "state,action_0,action_1,action_2,reward,next_state,episode,behaviour_prob"
    assert len(lines) == d.n_samples + 1
    df = pd.read_csv(out)
    np.testing.assert_array_equal(df["reward"].to_numpy(), d.rewards)
    np.testing.assert_array_equal(df["episode"].to_numpy(), d.chain)
    with gzip.open(write_transitions(d, tmp_path / "log.csv.gz"), "rt") as fh:
        assert fh.read().splitlines() == lines


def test_round_trip_awkward_floats(tmp_path: Path) -> None:
    rewards = np.array([0.1, -0.0, 5e-324, 1.7976931348623157e308, 1 / 3, -2.5e-300, 1e16])
    n = rewards.size
    d = Dataset.from_arrays(np.zeros(n, int), np.zeros(n, int), rewards, np.zeros(n, int))
    assert not d.has_behaviour_prob
    for name in ("a.csv", "a.parquet"):
        back = read_transitions(write_transitions(d, tmp_path / name))
        np.testing.assert_array_equal(back.rewards.view(np.int64), rewards.view(np.int64))
        assert not back.has_behaviour_prob  # no behaviour_prob column was written
    assert "behaviour_prob" not in (tmp_path / "a.csv").read_text()


def test_npz_round_trip_and_checks(tmp_path: Path) -> None:
    d = sampled()
    out = write_transitions(d, tmp_path / "d.npz")
    back = read_transitions(out)
    assert_same(back, d)
    np.testing.assert_array_equal(back.policies, d.policies)  # .npz keeps everything
    assert back.reward_noise == "gaussian"
    assert_same(load_dataset(out), d)
    assert_same(read_transitions(out, n_states=2, n_actions=4, reward_noise="gaussian"), d)
    assert_same(read_transitions(out, n_actions=(4, 4, 4)), d)
    with pytest.raises(ValueError, match="'columns' parameter of read_transitions must be None"):
        read_transitions(out, columns="state=s")
    with pytest.raises(TransitionFileError, match=expect(out, "n_states=2", "asks for 3")):
        read_transitions(out, n_states=3)
    with pytest.raises(TransitionFileError, match=expect(out, "(4, 4, 4)", "asks for (4, 4, 5)")):
        read_transitions(out, n_actions=(4, 4, 5))
    with pytest.raises(TransitionFileError, match=expect(out, "'gaussian'", "'bernoulli'")):
        read_transitions(out, reward_noise="bernoulli")
    bad = write(tmp_path / "bad.npz", "not a zip")
    with pytest.raises(TransitionFileError, match=expect(bad, "not a valid dataset")):
        read_transitions(bad)


def test_explicit_format_overrides_the_suffix(tmp_path: Path) -> None:
    d = sampled(n=50)
    for fmt in FORMATS:
        out = write_transitions(d, tmp_path / f"log_{fmt}.dat", format=fmt)
        assert_same(read_transitions(out, format=fmt), d)
    with pytest.raises(ValueError, match="'format' parameter of read_transitions must be one"):
        read_transitions(out, format="xlsx")
    with pytest.raises(ValueError, match="'format' parameter of write_transitions must be one"):
        write_transitions(d, tmp_path / "x.csv", format="CSV")


# --------------------------------------------------------------------------- formats, mapping


@pytest.mark.parametrize(
    ("name", "fmt"),
    [
        ("a.csv", "csv"),
        ("dir.v2/a.CSV", "csv"),
        ("a.csv.gz", "csv"),
        ("a.parquet", "parquet"),
        ("a.pq", "parquet"),
        ("a.npz", "npz"),
    ],
)
def test_transition_format(name: str, fmt: str) -> None:
    assert transition_format(name) == fmt
    assert transition_format(Path(name)) == fmt


@pytest.mark.parametrize("name", ["a.txt", "a.gz", "a.csv.bz2", "a", ".csv", "a.parquet.tmp"])
def test_transition_format_unknown_suffix(name: str) -> None:
    with pytest.raises(ValueError, match=r"must end in one of \.csv, \.csv\.gz, \.parquet, \.pq"):
        transition_format(name)


def test_transition_format_type() -> None:
    with pytest.raises(TypeError, match="'path' parameter of transition_format"):
        transition_format(3)  # type: ignore[arg-type]


def test_parse_columns_valid() -> None:
    spec = " state = s ,next_state=s2,reward=r,action_0=a,action_1=b,episode=ep,behaviour_prob=p"
    got = parse_columns(spec)
    assert got == {
        "state": "s",
        "next_state": "s2",
        "reward": "r",
        "action_0": "a",
        "action_1": "b",
        "episode": "ep",
        "behaviour_prob": "p",
    }
    assert parse_columns(got) == got
    assert parse_columns(None) == {} == parse_columns("") == parse_columns({})
    assert set(CANONICAL) == {"state", "reward", "next_state", "episode", "behaviour_prob"}


@pytest.mark.parametrize(
    ("spec", "match"),
    [
        ("stat=s", "unknown key 'stat'"),
        ("action=a", "unknown key 'action'"),
        ("action_01=a", "unknown key 'action_01'"),
        ("state", r"no '='"),
        ("state=s,", r"no '='"),
        ("state=", "empty file column name for 'state'"),
        ({"state": ""}, "empty file column name for 'state'"),
        ("state=s,state=t", "gives 'state' twice"),
        ("state=s,next_state=s", "maps both 'state' and 'next_state' to the file column 's'"),
        ("action_0=a,action_2=c", "consecutive from action_0 .*missing action_1"),
        ("action_1=b", "missing action_0"),
    ],
)
def test_parse_columns_errors(spec: Any, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        parse_columns(spec)


@pytest.mark.parametrize("spec", [3, ["state=s"], {"state": 3}, {1: "s"}])
def test_parse_columns_types(spec: Any) -> None:
    with pytest.raises(TypeError, match="'columns' parameter of parse_columns"):
        parse_columns(spec)


def test_column_mapping_order_and_extra_columns(tmp_path: Path) -> None:
    text = (
        "note,r,a1,s2,obs,a0,a2,ep,p,state\n"
        'x,0.5,4,1,0,1,2,7,0.25,9\n"a, ""quoted""\nnote",-1.5,0,0,1,0,0,7,1,9\n'
        "z,2,1,2,2,1,1,-3,0.5,9\n"
    )
    path = write(tmp_path / "mine.csv", text)
    spec = "state=obs,next_state=s2,reward=r,action_0=a0,action_1=a1,action_2=a2,episode=ep"
    mapping = {**parse_columns(spec), "behaviour_prob": "p"}
    frame = pd.read_csv(path)
    frame.to_parquet(tmp_path / "mine.parquet", index=False)
    for source in (path, tmp_path / "mine.parquet"):
        d = read_transitions(source, columns=mapping)
        assert d.states.tolist() == [0, 1, 2]  # the file's own 'state' column is ignored
        assert d.actions.tolist() == [[1, 4, 2], [0, 0, 0], [1, 1, 1]]
        assert d.rewards.tolist() == [0.5, -1.5, 2.0]
        assert d.next_states.tolist() == [1, 0, 2]
        assert d.behaviour_prob.tolist() == [0.25, 1.0, 0.5]
        assert d.chain.tolist() == [1, 1, 0]  # ids 7, 7, -3 renumbered in increasing order
        assert (d.n_states, d.action_shape) == (3, (2, 5, 3))  # inferred per agent
        given = read_transitions(source, columns=mapping, n_states=4, n_actions=(2, 5, 3))
        assert (given.n_states, given.action_shape) == (4, (2, 5, 3))
        assert read_transitions(source, columns=mapping, n_actions=6).action_shape == (6, 6, 6)
        assert read_transitions(source, columns=mapping, n_actions=[5]).action_shape == (5, 5, 5)
        with pytest.raises(TransitionFileError, match="has 3 action columns.*gives 2 counts"):
            read_transitions(source, columns=mapping, n_actions=(2, 5))
        with pytest.raises(
            TransitionFileError, match=expect(source, "row 1", "column 'a1' (action_1)", "[0, 2]")
        ):
            read_transitions(source, columns=mapping, n_actions=(2, 3, 3))


def test_canonical_columns_need_no_mapping(tmp_path: Path) -> None:
    path = write(tmp_path / "log.csv", "extra," + HEADER.strip() + ",episode\n")
    with path.open("a") as fh:
        fh.write("q,0,1,0,0.5,1,3\nq,1,0,2,1.0,0,3\n")
    d = read_transitions(path)
    assert (d.n_agents, d.action_shape, d.chain.tolist()) == (2, (2, 3), [0, 0])
    assert not d.has_behaviour_prob


def test_integral_floats_and_blank_lines(tmp_path: Path) -> None:
    path = write(tmp_path / "f.csv", HEADER + "0.0,1,+0,5,1e0\n\n1,0,2, 1.5 ,0\n")
    d = read_transitions(path)
    assert d.states.tolist() == [0, 1]
    assert d.next_states.tolist() == [1, 0]
    assert d.actions.tolist() == [[1, 0], [0, 2]]
    assert d.rewards.tolist() == [5.0, 1.5]


@pytest.mark.parametrize(
    ("header", "state"),
    [
        ("state", "0"),  # every column plain integers
        ("state", "0.0"),  # an integer column written as a float: pyarrow picks float64 for it
        # A quoted line break in the header: the columns are read as text, and plain
        # integers are still parsed exactly.
        ('state,"two\nlines"', "0"),
        ('state,"two\nlines"', "0.0"),
    ],
)
def test_large_episode_ids_stay_exact(tmp_path: Path, header: str, state: str) -> None:
    """Ids beyond 2**53 (e.g. nanosecond timestamps) must not merge when read as floats."""
    big = 1_700_000_000_000_000_000
    extra = "x," if "lines" in header else ""
    rows = [f"{state},{extra}1,0.5,0,{big + i % 2}" for i in range(5)]
    text = f"{header},action_0,reward,next_state,episode\n" + "\n".join(rows) + "\n"
    d = read_transitions(write(tmp_path / "ids.csv", text))
    assert d.chain.tolist() == [0, 1, 0, 1, 0]
    assert d.states.tolist() == [0] * 5


def test_parameter_errors(tmp_path: Path) -> None:
    path = write(tmp_path / "ok.csv", HEADER + "0,1,0,0.5,1\n")
    with pytest.raises(ValueError, match="'n_states' parameter of read_transitions"):
        read_transitions(path, n_states=0)
    with pytest.raises(TypeError, match="'n_actions' parameter of read_transitions"):
        read_transitions(path, n_actions="3")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="'n_actions' parameter of read_transitions"):
        read_transitions(path, n_actions=())
    with pytest.raises(ValueError, match="'reward_noise' parameter of read_transitions"):
        read_transitions(path, reward_noise="poisson")
    with pytest.raises(TypeError, match="'dataset' parameter of write_transitions"):
        write_transitions("data", tmp_path / "x.csv")  # type: ignore[arg-type]
    with pytest.raises(ValueError, match=r"'n_states' parameter of read_transitions.*100000\]"):
        read_transitions(path, n_states=10**9)
    with pytest.raises(ValueError, match=r"'n_actions' parameter of read_transitions.*1000000\]"):
        read_transitions(path, n_actions=(2, 10**9))
    with pytest.raises(TypeError, match="'columns' parameter of read_transitions"):
        read_transitions(path, columns=3)  # type: ignore[arg-type]
    with pytest.raises(TypeError, match="'path' parameter of read_transitions"):
        read_transitions(b"ok.csv")  # type: ignore[arg-type]


# --------------------------------------------------------------------------- file errors


def test_file_errors(tmp_path: Path) -> None:
    missing = tmp_path / "nope.csv"
    with pytest.raises(TransitionFileError, match=expect(missing, "does not exist")) as info:
        read_transitions(missing)
    assert (info.value.path, info.value.row, info.value.column) == (str(missing), None, None)
    folder = tmp_path / "dir.csv"
    folder.mkdir()
    with pytest.raises(TransitionFileError, match=expect(folder, "is a directory")):
        read_transitions(folder)
    empty = write(tmp_path / "empty.csv", "")
    with pytest.raises(TransitionFileError, match=expect(empty, "is empty (0 bytes)")):
        read_transitions(empty)
    header = write(tmp_path / "header.csv", HEADER)
    with pytest.raises(TransitionFileError, match=expect(header, "a header but no data rows")):
        read_transitions(header)
    blank = write(tmp_path / "blank.csv", "\n" + HEADER + "0,1,0,0.5,1\n")
    with pytest.raises(TransitionFileError, match=expect(blank, "empty line 1")):
        read_transitions(blank)
    fake = write(tmp_path / "text.parquet", HEADER + "0,1,0,0.5,1\n")
    with pytest.raises(TransitionFileError, match=expect(fake, "is not a Parquet file")):
        read_transitions(fake)
    binary = tmp_path / "binary.csv"
    binary.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff\xfe\x00")
    with pytest.raises(TransitionFileError, match=expect(binary, "not a CSV file", "UTF-8")):
        read_transitions(binary)
    not_gz = write(tmp_path / "plain.csv.gz", HEADER + "0,1,0,0.5,1\n")
    with pytest.raises(TransitionFileError, match=expect(not_gz, "gzip-compressed CSV")):
        read_transitions(not_gz)
    pd.DataFrame({"state": [], "action_0": [], "reward": [], "next_state": []}).to_parquet(
        tmp_path / "rows.parquet"
    )
    with pytest.raises(TransitionFileError, match="'.*rows.parquet' has no rows"):
        read_transitions(tmp_path / "rows.parquet")


def test_unreadable_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    path = write(tmp_path / "locked.csv", HEADER + "0,1,0,0.5,1\n")
    path.chmod(0)
    if not hasattr(os, "geteuid") or os.geteuid() == 0:  # root reads anything: pretend
        monkeypatch.setattr(os, "access", lambda *args, **kwargs: False)
    try:
        with pytest.raises(TransitionFileError, match=expect(path, "cannot be read")):
            read_transitions(path)
    finally:
        path.chmod(0o600)


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
@pytest.mark.parametrize(
    ("header", "columns", "match", "column"),
    [
        (
            "state,action_0,next_state",
            None,
            [
                "missing the required column 'reward'",
                "['state', 'action_0', 'next_state']",
                "columns=",
                "--columns reward=",
            ],
            "reward",
        ),
        ("state,reward,next_state", None, ["no action columns", "columns="], None),
        (
            "state,action_0,action_2,reward,next_state",
            None,
            ["action_0, action_2", "consecutive", "action_1 is missing"],
            None,
        ),
        (
            "state,action_0,reward,next_state",
            "state=obs",
            ["no column 'obs'", "given for 'state'"],
            "obs",
        ),
        (
            "state,state,action_0,reward,next_state",
            None,
            ["column name 'state' more than once (columns 1 and 2)"],
            "state",
        ),
        (
            "state,action_0,state2,next_state",
            "reward=state",
            ["'state' would be read both as 'state' and as 'reward'"],
            "state",
        ),
    ],
)
def test_column_errors(
    tmp_path: Path,
    suffix: str,
    header: str,
    columns: str | None,
    match: list[str],
    column: str | None,
) -> None:
    names = header.split(",")
    path = tmp_path / f"cols{suffix}"
    if suffix == ".csv":
        write(path, header + "\n" + ",".join(["1"] * len(names)) + "\n")
    else:
        arrays = [pa.array([1]) for _ in names]
        pq.write_table(pa.Table.from_arrays(arrays, names=names), path)
    with pytest.raises(TransitionFileError, match=expect(path, *match)) as info:
        read_transitions(path, columns=columns)
    assert info.value.column == column


def test_duplicate_ignored_column_is_harmless(tmp_path: Path) -> None:
    path = write(tmp_path / "dup.csv", "x,x," + HEADER + "a,b,0,1,0,0.5,1\n")
    assert read_transitions(path).n_samples == 1


@pytest.mark.parametrize(
    ("body", "row", "line", "fields"),
    [
        ("0,1,0,0.5,1\n1,0,2,1.0\n", 2, 3, 4),  # pandas would fill the missing field with NaN
        ("0,1,0,0.5,1\n1,0,2,1.0,0,9\n", 2, 3, 6),
        ("0,1,0,0.5,1\n\n\n1,0,2,1.0,0,9\n", 2, 5, 6),  # blank lines are not rows
        ("0,1,0,0.5,1\n1,0,2,1,0\n1\n1,x,2,1,0\n", 3, 4, 1),  # the first problem wins
    ],
)
def test_ragged_rows(tmp_path: Path, body: str, row: int, line: int, fields: int) -> None:
    path = write(tmp_path / "ragged.csv", HEADER + body)
    message = [f"row {row} (line {line}) has {fields} fields", "header has 5"]
    with pytest.raises(TransitionFileError, match=expect(path, *message)) as info:
        read_transitions(path)
    assert (info.value.row, info.value.line, info.value.column) == (row, line, None)


def test_line_numbers_with_embedded_newlines(tmp_path: Path) -> None:
    text = 'state,action_0,reward,next_state,note\n0,1,1,1,"two\nlines"\n1,-1,1,1,x\n'
    path = write(tmp_path / "nl.csv", text)
    with pytest.raises(TransitionFileError, match=expect(path, "row 2 (line 4)", "'-1'")):
        read_transitions(path)
    header = write(tmp_path / "nlh.csv", 'state,"a\nb",action_0,reward,next_state\n0,9,1,1,1\n')
    assert read_transitions(header).actions.tolist() == [[1]]


def test_line_of_a_record_spanning_lines(tmp_path: Path) -> None:
    text = 'state,action_0,reward,next_state,note\n0,1,1,1,x\n1,-1,1,1,"two\nlines"\n2,0,1,1,y\n'
    path = write(tmp_path / "span.csv", text)
    with pytest.raises(TransitionFileError, match=expect(path, "row 2 (line 3)", "'-1'")):
        read_transitions(path)


def test_line_breaks_in_values_across_read_blocks(tmp_path: Path) -> None:
    """pyarrow reads big files in blocks; a quoted line break must not split a row."""
    n = 80_000  # about 1.7 MB: more than one block
    rows = [f'{i % 5},{i % 3},{i}.25,{(i + 1) % 5},"a\nb,{i}"' for i in range(n)]
    path = write(tmp_path / "big.csv", "\n".join(["state,action_0,reward,next_state,note", *rows]))
    d = read_transitions(path)
    assert d.n_samples == n
    np.testing.assert_array_equal(d.rewards, np.arange(n) + 0.25)


@pytest.mark.parametrize("suffix", [".csv", ".parquet"])
def test_first_offending_row_then_column_wins(tmp_path: Path, suffix: str) -> None:
    frame = pd.DataFrame({"state": [0, 1, 1, 0], "action_0": [1, 0, 1, 0]})
    frame["reward"] = [0.0, 1.0, -np.inf, 0.5]  # row 3
    frame["next_state"] = [1, -1, 0, 0]  # row 2: reported first
    frame["episode"] = [0.0, 0.5, 1.0, 1.0]  # row 2 too, but a later column
    path = tmp_path / f"two{suffix}"
    if suffix == ".csv":
        frame.to_csv(path, index=False)
    else:
        frame.to_parquet(path, index=False)
    with pytest.raises(TransitionFileError, match=expect(path, "row 2", "'next_state'")):
        read_transitions(path)
    frame = frame[["episode", "state", "action_0", "reward", "next_state"]]  # episode first
    if suffix == ".csv":
        frame.to_csv(path, index=False)
    else:
        frame.to_parquet(path, index=False)
    with pytest.raises(TransitionFileError, match=expect(path, "row 2", "'episode'")):
        read_transitions(path)


@pytest.mark.parametrize(
    ("column", "cell", "allowed", "got", "kwargs"),
    [
        ("reward", "nan", "finite numbers", "'nan'", {}),
        ("reward", "", "finite numbers", "'' (an empty cell)", {}),
        ("reward", "-inf", "finite numbers", "'-inf'", {}),
        ("reward", "abc", "finite numbers", "'abc'", {}),
        ("state", "-1", "non-negative integers", "'-1'", {}),
        ("state", "1.5", "non-negative integers", "'1.5'", {}),
        ("state", "abc", "non-negative integers", "'abc'", {}),
        ("next_state", "1e30", "non-negative integers", "'1e30'", {}),
        ("action_1", "-2", "non-negative integers", "'-2'", {}),
        ("action_1", "3", "integers in [0, 2] (n_actions[1]=3)", "'3'", {"n_actions": (2, 3)}),
        ("action_0", "2", "integers in [0, 1] (n_actions=2)", "'2'", {"n_actions": 2}),
        ("next_state", "5", "integers in [0, 4] (n_states=5)", "'5'", {"n_states": 5}),
        ("episode", "0.5", "integers (episode ids)", "'0.5'", {}),
        ("episode", "x", "integers (episode ids)", "'x'", {}),
        ("behaviour_prob", "0", "probabilities in (0, 1]", "'0'", {}),
        ("behaviour_prob", "1.0000001", "probabilities in (0, 1]", "'1.0000001'", {}),
        ("behaviour_prob", "NaN", "probabilities in (0, 1]", "'NaN'", {}),
    ],
)
def test_bad_cells_csv(
    tmp_path: Path, column: str, cell: str, allowed: str, got: str, kwargs: dict[str, Any]
) -> None:
    names = ["state", "action_0", "action_1", "reward", "next_state", "episode", "behaviour_prob"]
    rows = [["0", "1", "0", "0.5", "1", "4", "0.5"] for _ in range(3)]
    rows[1][names.index(column)] = cell
    path = write(tmp_path / "cells.csv", "\n".join(",".join(r) for r in [names, *rows]) + "\n")
    message = [f"row 2 (line 3), column {column!r} must hold {allowed}. Got {got} instead."]
    with pytest.raises(TransitionFileError, match=expect(path, *message)) as info:
        read_transitions(path, **kwargs)
    assert (info.value.row, info.value.line, info.value.column) == (2, 3, column)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cells.csv"]  # nothing written


@pytest.mark.parametrize(
    ("column", "values", "match"),
    [
        ("reward", [0.5, np.nan, 1.0], "must hold finite numbers. Got a missing value (null)"),
        ("reward", [0.5, np.inf, 1.0], "must hold finite numbers. Got inf instead"),
        ("reward", ["0.5", "abc", "1"], "must hold finite numbers. Got 'abc' instead"),
        ("state", [0, -1, 1], "must hold non-negative integers. Got -1 instead"),
        ("state", [0.0, 1.5, 1.0], "must hold non-negative integers. Got 1.5 instead"),
        ("state", [0.0, np.nan, 1.0], "non-negative integers. Got a missing value (null)"),
        ("behaviour_prob", [0.5, 1.5, 1.0], "probabilities in (0, 1]. Got 1.5 instead"),
    ],
)
def test_bad_cells_parquet(tmp_path: Path, column: str, values: list[Any], match: str) -> None:
    frame = pd.DataFrame({"state": [0, 1, 1], "action_0": [1, 0, 1], "reward": [0.0, 1.0, 0.5]})
    frame["next_state"] = [1, 1, 0]
    frame["behaviour_prob"] = [0.5, 0.5, 0.5]
    frame[column] = values
    path = tmp_path / "cells.parquet"
    frame.to_parquet(path, index=False)
    with pytest.raises(TransitionFileError, match=expect(path, f"row 2, column {column!r}", match)):
        read_transitions(path)


@pytest.mark.parametrize(
    ("values", "typ"),
    [
        (["0", "1", "1"], "string (numbers stored as text)"),
        ([True, False, True], "bool"),
        (pd.to_datetime(["2020-01-01"] * 3), "timestamp"),
    ],
)
def test_parquet_column_types(tmp_path: Path, values: Any, typ: str) -> None:
    frame = pd.DataFrame({"state": values, "action_0": [1, 0, 1], "reward": [0.0, 1.0, 0.5]})
    frame["next_state"] = [1, 1, 0]
    path = tmp_path / "types.parquet"
    frame.to_parquet(path, index=False)
    message = ["column 'state' must be an integer or float column", f"Parquet type {typ}"]
    with pytest.raises(TransitionFileError, match=expect(path, *message)) as info:
        read_transitions(path)
    assert (info.value.row, info.value.column) == (None, "state")


def test_parquet_integer_types(tmp_path: Path) -> None:
    table = pa.table(
        {
            "state": pa.array([0, 1], pa.uint8()),
            "action_0": pa.array([2, 0], pa.int16()),
            "reward": pa.array([0.5, 1.0], pa.float32()),
            "next_state": pa.array([1, 0], pa.uint64()),
            "episode": pa.array([-(2**62), 2**62], pa.int64()),
        }
    )
    pq.write_table(table, tmp_path / "ints.parquet")
    d = read_transitions(tmp_path / "ints.parquet")
    assert d.states.tolist() == [0, 1]
    assert d.actions.tolist() == [[2], [0]]
    assert d.rewards.tolist() == [0.5, 1.0]
    assert d.chain.tolist() == [0, 1]
    table = table.set_column(3, "next_state", pa.array([1, 2**64 - 1], pa.uint64()))
    pq.write_table(table, tmp_path / "big.parquet")
    with pytest.raises(TransitionFileError, match="row 2, column 'next_state'"):
        read_transitions(tmp_path / "big.parquet")


# --------------------------------------------------------------------------- writing


def test_write_is_atomic(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    d = sampled(n=50)
    with pytest.raises(ValueError, match="does not exist"):
        write_transitions(d, tmp_path / "missing_dir" / "log.csv")
    (tmp_path / "dir.csv").mkdir()
    with pytest.raises(ValueError, match="must name a file. Got the directory"):
        write_transitions(d, tmp_path / "dir.csv")
    (tmp_path / "dir.csv").rmdir()
    target = write(tmp_path / "log.csv", "old content\n")
    pacsv = pytest.importorskip("pyarrow.csv")

    def broken(table: Any, fh: Any, **kwargs: Any) -> None:
        fh.write(b"0,1,2,")  # half a row, then a failure
        raise OSError("disk full")

    monkeypatch.setattr(pacsv, "write_csv", broken)
    with pytest.raises(OSError, match="disk full"):
        write_transitions(d, target)
    assert target.read_text() == "old content\n"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["log.csv"]


def test_error_attributes_and_pickling(tmp_path: Path) -> None:
    path = write(tmp_path / "p.csv", HEADER + "0,1,0,0.5,1\n0,1,0,oops,1\n")
    with pytest.raises(TransitionFileError) as info:
        read_transitions(path)
    err = info.value
    assert isinstance(err, ValueError)
    assert (err.path, err.row, err.line, err.column) == (str(path), 2, 3, "reward")
    back = pickle.loads(pickle.dumps(err))
    assert (str(back), back.path, back.row, back.line, back.column) == (
        str(err),
        err.path,
        err.row,
        err.line,
        err.column,
    )


# --------------------------------------------------------------------------- properties


@st.composite
def tables(draw: st.DrawFn) -> dict[str, Any]:
    """A random valid table: columns, the sizes used, and the order of the columns."""
    n_agents = draw(st.integers(1, 4))
    n_rows = draw(st.integers(1, 50))
    n_states = draw(st.integers(1, 6))
    counts = draw(st.lists(st.integers(1, 5), min_size=n_agents, max_size=n_agents))
    lists = st.lists
    cols: dict[str, Any] = {
        "state": draw(lists(st.integers(0, n_states - 1), min_size=n_rows, max_size=n_rows)),
        "reward": draw(
            lists(
                st.floats(allow_nan=False, allow_infinity=False),
                min_size=n_rows,
                max_size=n_rows,
            )
        ),
        "next_state": draw(lists(st.integers(0, n_states - 1), min_size=n_rows, max_size=n_rows)),
    }
    for i, c in enumerate(counts):
        cols[f"action_{i}"] = draw(lists(st.integers(0, c - 1), min_size=n_rows, max_size=n_rows))
    if draw(st.booleans()):
        cols["episode"] = draw(
            lists(st.integers(-(2**40), 2**40), min_size=n_rows, max_size=n_rows)
        )
    if draw(st.booleans()):
        prob = st.floats(0.0, 1.0, exclude_min=True)
        cols["behaviour_prob"] = draw(lists(prob, min_size=n_rows, max_size=n_rows))
    if draw(st.booleans()):
        # An ignored text column with the characters CSV must quote (and line breaks).
        note = st.text(string.ascii_letters + ',"\n ', max_size=8)
        cols["note"] = draw(lists(note, min_size=n_rows, max_size=n_rows))
    order = draw(st.permutations(sorted(cols)))
    return {"cols": cols, "order": order, "n_states": n_states, "counts": tuple(counts)}


def check_equal(d: Dataset, table: dict[str, Any]) -> None:
    cols = table["cols"]
    n_agents = len(table["counts"])
    np.testing.assert_array_equal(d.states, cols["state"])
    np.testing.assert_array_equal(d.next_states, cols["next_state"])
    actions = np.array([cols[f"action_{i}"] for i in range(n_agents)]).T
    np.testing.assert_array_equal(d.actions, actions)
    rewards = np.array(cols["reward"], dtype=float)
    np.testing.assert_array_equal(d.rewards.view(np.int64), rewards.view(np.int64))
    if "episode" in cols:
        np.testing.assert_array_equal(d.chain, np.unique(cols["episode"], return_inverse=True)[1])
    else:
        assert d.chain.tolist() == [0] * len(cols["state"])
    if "behaviour_prob" in cols:
        np.testing.assert_array_equal(d.behaviour_prob, cols["behaviour_prob"])
    else:
        assert not d.has_behaviour_prob


@settings(max_examples=40, deadline=None, derandomize=True)
@given(table=tables())
def test_random_valid_tables_load_exactly(
    tmp_path_factory: pytest.TempPathFactory, table: dict[str, Any]
) -> None:
    folder = tmp_path_factory.mktemp("valid")
    frame = pd.DataFrame({k: table["cols"][k] for k in table["order"]})
    frame.to_csv(folder / "t.csv", index=False)
    frame.to_parquet(folder / "t.parquet", index=False)
    for name in ("t.csv", "t.parquet"):
        check_equal(read_transitions(folder / name), table)
        d = read_transitions(folder / name, n_states=table["n_states"], n_actions=table["counts"])
        check_equal(d, table)
        assert (d.n_states, d.action_shape) == (table["n_states"], table["counts"])


# Every class of corruption: (kind, role of the cell, text written to CSV, value written to
# Parquet). "limit" is the first value past the range (n_states or the agent's n_actions,
# which the reader is given). Each class is a separate test case, so every one is tried.
CORRUPTIONS: list[tuple[str, str, str, Any]] = [
    ("cell", "reward", "nan", np.nan),
    ("cell", "reward", "", np.nan),
    ("cell", "reward", "inf", np.inf),
    ("cell", "reward", "-inf", -np.inf),
    ("cell", "reward", "abc", "abc"),
    ("cell", "integer", "-1", -1),
    ("cell", "integer", "1.5", 1.5),
    ("cell", "integer", "abc", "abc"),
    ("cell", "integer", "", np.nan),
    ("cell", "integer", "limit", "limit"),
    ("cell", "episode", "0.5", 0.5),
    ("cell", "episode", "abc", "abc"),
    ("cell", "episode", "", np.nan),
    ("cell", "behaviour_prob", "0", 0.0),
    ("cell", "behaviour_prob", "-0.5", -0.5),
    ("cell", "behaviour_prob", "1.5", 1.5),
    ("cell", "behaviour_prob", "nan", np.nan),
    ("cell", "behaviour_prob", "x", "x"),
    ("ragged", "", "extra", None),
    ("ragged", "", "short", None),
    ("drop", "", "", None),
    ("duplicate", "", "", None),
]


@st.composite
def corruptions(draw: st.DrawFn, kind: str, role: str, text: str, value: Any) -> dict[str, Any]:
    table = draw(tables())
    cols = table["cols"]
    cols.setdefault("episode", [0] * len(cols["state"]))
    cols.setdefault("behaviour_prob", [0.5] * len(cols["state"]))
    cols.pop("note", None)  # one record per line, so a row's line is row + 1
    order = [c for c in table["order"] if c in cols] + [
        c for c in ("episode", "behaviour_prob") if c not in table["order"]
    ]
    row = draw(st.integers(0, len(cols["state"]) - 1))
    if kind == "cell" and role == "integer":
        integer = ["state", "next_state", *(f"action_{i}" for i in range(len(table["counts"])))]
        column = draw(st.sampled_from(integer))
    elif kind == "cell":
        column = role
    elif kind == "drop":
        column = draw(st.sampled_from(["state", "reward", "next_state", "action_0"]))
    else:
        column = draw(st.sampled_from(order))
    if text == "limit":
        limit = (
            table["n_states"]
            if column in ("state", "next_state")
            else table["counts"][int(column.split("_")[1])]
        )
        text, value = str(limit), limit
    table.update(order=order, kind=kind, row=row, column=column, text=text, value=value)
    return table


def corrupt_csv(table: dict[str, Any], path: Path) -> None:
    cols, order = table["cols"], list(table["order"])
    cells = {k: [repr(v) if isinstance(v, float) else str(v) for v in cols[k]] for k in order}
    if table["kind"] == "cell":
        cells[table["column"]][table["row"]] = table["text"]
    if table["kind"] == "drop":
        order.remove(table["column"])
    if table["kind"] == "duplicate":
        order.append(table["column"])  # a second column of the same name
    lines = [",".join(order)]
    for r in range(len(cols["state"])):
        fields = [cells[k][r] for k in order]
        if table["kind"] == "ragged" and r == table["row"]:
            fields = [*fields, "7"] if table["text"] == "extra" else fields[:-1]
        lines.append(",".join(fields))
    path.write_text("\n".join(lines) + "\n")


def corrupt_parquet(table: dict[str, Any], path: Path) -> None:
    cols, order = table["cols"], list(table["order"])
    frame = pd.DataFrame({k: cols[k] for k in order})
    if table["kind"] == "cell":
        name, value = table["column"], table["value"]
        if isinstance(value, str):
            frame[name] = frame[name].map(repr if frame[name].dtype.kind == "f" else str)
        else:
            frame[name] = frame[name].astype(float)
        frame.loc[table["row"], name] = value
    if table["kind"] == "drop":
        frame = frame.drop(columns=table["column"])
    names = list(frame.columns)
    if table["kind"] == "duplicate":
        names.append(table["column"])  # a second column of the same name
    arrays = [pa.array(frame[c].to_numpy(), from_pandas=True) for c in names]
    pq.write_table(pa.Table.from_arrays(arrays, names=names), path)


@pytest.mark.parametrize("corruption", CORRUPTIONS, ids=lambda c: "-".join(map(str, c[:3])))
@settings(max_examples=8, deadline=None, derandomize=True)
@given(data=st.data())
def test_random_corruptions_are_reported(
    tmp_path_factory: pytest.TempPathFactory,
    corruption: tuple[str, str, str, Any],
    data: st.DataObject,
) -> None:
    table = data.draw(corruptions(*corruption))
    folder = tmp_path_factory.mktemp("bad")
    kind, row, column = table["kind"], table["row"], table["column"]
    formats = ["csv"] if kind == "ragged" else ["csv", "parquet"]
    for fmt in formats:
        path = folder / f"t.{fmt}"
        (corrupt_csv if fmt == "csv" else corrupt_parquet)(table, path)
        before = sorted(folder.iterdir())
        with pytest.raises(TransitionFileError) as info:
            read_transitions(path, n_states=table["n_states"], n_actions=table["counts"])
        err, message = info.value, str(info.value)
        assert sorted(folder.iterdir()) == before  # reading writes nothing
        assert message.startswith(f"Transitions file {str(path)!r}"), message
        assert err.path == str(path)
        if kind == "cell":
            at = f"row {row + 1}" + (f" (line {row + 2})" if fmt == "csv" else "")
            assert f"{at}, column {column!r} must hold" in message, message
            assert (err.row, err.column) == (row + 1, column), message
        elif kind == "ragged":
            assert f"row {row + 1} (line {row + 2}) has" in message, message
            assert (err.row, err.line, err.column) == (row + 1, row + 2, None), message
        elif kind == "drop":
            assert column in message, message
            assert "columns=" in message, message
            assert err.row is None, message
        else:
            assert f"column name {column!r} more than once" in message, message
            assert (err.row, err.column) == (None, column), message


@pytest.mark.skipif(not hasattr(os, "mkfifo"), reason="needs FIFOs")
def test_a_fifo_or_device_input_is_refused_before_it_is_opened(tmp_path: Path) -> None:
    # Opening a FIFO for reading blocks until a writer comes: the reader must not open it.
    import signal

    def hung(signum: int, frame: Any) -> None:
        raise AssertionError("read_transitions opened the FIFO and blocked")

    fifo = tmp_path / "log.csv"
    os.mkfifo(fifo)
    previous = signal.signal(signal.SIGALRM, hung)
    signal.alarm(10)  # a regression fails here instead of hanging the suite
    try:
        with pytest.raises(TransitionFileError, match="not a regular file"):
            read_transitions(fifo)
        if os.path.exists("/dev/zero"):  # a device that never ends
            with pytest.raises(TransitionFileError, match="not a regular file"):
                read_transitions("/dev/zero", format="csv")
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, previous)
