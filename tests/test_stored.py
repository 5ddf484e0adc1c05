"""Groupings kept on disk (estimators.stored): the same grouping read back from plain
``.npy`` files, array by array when used, merged a state at a time, fitted to the same model."""

from __future__ import annotations

import functools
import gc
from pathlib import Path

import numpy as np
import pytest

import tesseract_mb.estimators.stored as stored_module
from tesseract_mb import Dataset, generate_mmdp, random_policy, sample_transitions
from tesseract_mb.estimators.observations import (
    Observations,
    StateObservations,
    _Merger,
    group_observations,
    merge_observations,
)
from tesseract_mb.estimators.registry import fit_model
from tesseract_mb.estimators.stored import (
    Spiller,
    StoredStateObservations,
    merge_ranges,
    merge_spilled,
    spill,
    spill_state,
)
from tesseract_mb.sparse import row_keys

FIELDS = (
    "coords",
    "counts",
    "reward_sum",
    "reward_sq_sum",
    "next_counts",
    "inv_prob_sum",
    "reward_ipw_sum",
    "next_ipw_sum",
)


@pytest.fixture(scope="module")
def data() -> Dataset:
    mmdp = generate_mmdp(3, 4, 3, rng=0)
    return sample_transitions(mmdp, random_policy(3, 3, 4, delta=0.05, rng=1), 4000, rng=2)


def assert_same_state(a: StateObservations, b: StateObservations) -> None:
    assert (a.state, a.shape, a.n_distinct, a.n_samples) == (b.state, b.shape, b.n_distinct,
                                                            b.n_samples)  # fmt: skip
    assert a.has_ipw == b.has_ipw
    for name in FIELDS:
        x, y = getattr(a, name), getattr(b, name)
        assert (x is None) == (y is None), name
        if x is not None:
            assert x.dtype == y.dtype, name
            np.testing.assert_array_equal(x, y, err_msg=name)
            if name not in ("coords", "counts", "next_counts"):
                np.testing.assert_array_equal(a.residual(name), b.residual(name), err_msg=name)


@pytest.mark.parametrize("ipw", [True, False])
def test_a_spilled_grouping_reads_back_every_array(data, tmp_path: Path, ipw: bool) -> None:
    obs = group_observations(data, ipw=ipw)
    stored = spill(obs, tmp_path / "g")
    assert isinstance(stored, Observations)
    assert (stored.n_states, stored.shape, stored.n_samples) == (obs.n_states, obs.shape,
                                                                 obs.n_samples)  # fmt: skip
    assert stored.has_ipw is ipw
    for a, b in zip(stored.states, obs.states, strict=True):
        assert isinstance(a, StoredStateObservations)
        assert isinstance(a, StateObservations)  # what every estimator takes
        assert_same_state(a, b)
        np.testing.assert_array_equal(a.next_freq, b.next_freq)
        np.testing.assert_array_equal(a.reward_mean, b.reward_mean)
        if not ipw:
            with pytest.raises(ValueError, match="without them"):
                a.residual("inv_prob_sum")


def test_stored_arrays_are_read_per_access_from_plain_files(data, tmp_path: Path) -> None:
    """Nothing is held between accesses; the files load with allow_pickle=False."""
    obs = group_observations(data)
    st = spill_state(obs.states[1], tmp_path / "s")
    assert not any(isinstance(v, np.ndarray) for v in vars(st).values())
    first, again = st.coords, st.coords
    assert not np.shares_memory(first, again)
    files = sorted(p.name for p in (tmp_path / "s").iterdir())
    assert {"coords.npy", "residual_reward_sum.npy"} <= set(files)
    for f in (tmp_path / "s").iterdir():
        np.load(f, allow_pickle=False)
    for name in ("coords", "counts"):  # the sizes are kept, not read from the files
        (tmp_path / "s" / f"{name}.npy").rename(tmp_path / f"{name}.npy")
    assert (st.n_distinct, st.n_samples) == (obs.states[1].n_distinct, obs.states[1].n_samples)
    for name in ("coords", "counts"):
        (tmp_path / f"{name}.npy").rename(tmp_path / "s" / f"{name}.npy")
    np.save(tmp_path / "s" / "counts.npy", np.zeros(3))  # a file changed underneath
    assert st.counts.shape == (3,)
    with pytest.raises(ValueError, match="'directory' parameter of spill_state must not exist"):
        spill_state(obs.states[1], tmp_path / "s")  # never writes over another grouping


def test_merge_spilled_is_merge_observations(data, tmp_path: Path) -> None:
    """Stored or in-memory parts, the merge is merge_observations', bit for bit."""
    cut = data.n_samples // 3
    parts = [group_observations(data.subset(np.arange(data.n_samples) < cut)),
             group_observations(data.subset(np.arange(data.n_samples) >= cut))]  # fmt: skip
    want = merge_observations(parts)
    stored = [spill(p, tmp_path / f"p{i}") for i, p in enumerate(parts)]
    held = [stored[0], parts[1]]  # one stored, one in memory
    got = merge_spilled(held, tmp_path / "all")
    assert held == []  # the parts are let go
    for a, b in zip(got.states, want.states, strict=True):
        assert isinstance(a, StoredStateObservations)
        assert_same_state(a, b)
    whole = group_observations(data)
    for a, b in zip(got.states, whole.states, strict=True):
        assert_same_state(a, b)


@pytest.mark.parametrize("ipw", [True, False])
def test_range_merges_are_the_whole_merge_to_the_last_bit(
    data, tmp_path: Path, ipw: bool, monkeypatch: pytest.MonkeyPatch
) -> None:
    """merge_ranges in ranges of 7 rows, of stored, segmented and in-memory parts: the
    merge of the whole parts; a segmented state reads back rows and keys as one file."""
    monkeypatch.setattr(stored_module, "MERGE_ROWS", 7)
    n = data.n_samples
    bounds = [0, n // 5, n // 2, n]
    parts = [group_observations(data.subset((np.arange(n) >= a) & (np.arange(n) < b)), ipw=ipw)
             for a, b in zip(bounds[:-1], bounds[1:], strict=False)]  # fmt: skip
    want = merge_observations(parts)
    s = 1
    first = merge_ranges([parts[0].states[s], parts[1].states[s]], tmp_path / "m1")
    assert first._segments is not None
    assert len(first._segments) > 2  # ranges of 7 rows
    assert_same_state(first, merge_observations(parts[:2]).states[s])
    stored = spill_state(parts[2].states[s], tmp_path / "p2")
    got = merge_ranges([first, stored, parts[2].states[s]], tmp_path / "m2")  # p2 twice
    twice = merge_observations([*parts, group_observations(
        data.subset(np.arange(n) >= bounds[2]), ipw=ipw)]).states[s]  # fmt: skip
    assert_same_state(got, twice)
    one = merge_ranges([first, stored], tmp_path / "m3")
    assert_same_state(one, want.states[s])
    np.testing.assert_array_equal(one.keys(), row_keys(want.states[s].coords, one.shape))
    lo, hi = 5, min(40, one.n_distinct)
    part = one.rows(lo, hi)
    for name in FIELDS:
        x = getattr(want.states[s], name)
        if x is not None:
            np.testing.assert_array_equal(getattr(part, name), x[lo:hi], err_msg=name)
    assert merge_ranges([one], tmp_path / "m4") is one  # nothing to merge
    assert not (tmp_path / "m4").exists()


def test_a_spiller_keeps_large_merges_as_runs_and_merges_them_once(
    data, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Spiller(threshold=0): every merge writes its in-memory parts as runs (nothing is
    merged on disk); stored() merges each state's runs once and removes their files."""
    monkeypatch.setattr(stored_module, "MERGE_ROWS", 11)
    chunks = [data.subset((np.arange(data.n_samples) // 500) == k) for k in range(8)]
    sp = Spiller(tmp_path / "spill", threshold=0)
    merger = _Merger(sp.merge)
    for chunk in chunks:
        merger.add(group_observations(chunk))
    result = merger.result()
    runs = result.states[0]
    assert type(runs).__name__ == "_Runs"
    assert len(runs.parts) == 8  # every chunk's grouping written once, none merged
    final = sp.stored(result)
    want = group_observations(data)
    for a, b in zip(final.states, want.states, strict=True):
        assert isinstance(a, StoredStateObservations)
        assert_same_state(a, b)
    left = sorted(p.name for p in (tmp_path / "spill").iterdir())
    assert left == [final.states[0]._dir.parent.name]  # the runs' files are gone


def test_a_model_fitted_from_stored_states_is_the_in_memory_one(data, tmp_path: Path) -> None:
    obs = group_observations(data, ipw=False)
    stored = spill(obs, tmp_path / "g")
    for method in ("als", "tabular"):
        a = fit_model(method, obs, reward_rank=2, transition_rank=2, rng=0)
        b = fit_model(method, stored, reward_rank=2, transition_rank=2, rng=0)
        coords = data.actions[:50]
        states = data.states[:50]
        np.testing.assert_array_equal(a.reward_at(states, coords), b.reward_at(states, coords))
        np.testing.assert_array_equal(
            a.next_state_probs(states, coords), b.next_state_probs(states, coords)
        )


def test_the_owner_lives_as_long_as_a_stored_state(data, tmp_path: Path) -> None:
    """``fit`` passes its temporary directory: the files outlive every stored state."""
    import weakref

    class Owner:
        pass

    owner = Owner()
    alive = weakref.ref(owner)
    stored = spill(group_observations(data), tmp_path / "g", owner)
    merged = merge_spilled([stored], tmp_path / "all", owner)
    del owner, stored
    gc.collect()
    assert alive() is not None
    assert merged.states[0].counts.sum() == group_observations(data).states[0].counts.sum()
    del merged
    gc.collect()
    assert alive() is None


@pytest.mark.parametrize("merge_rows", [None, 7])
def test_the_grouped_baseline_is_the_whole_tabular_model_scored(
    data, tmp_path: Path, merge_rows: int | None, monkeypatch: pytest.MonkeyPatch
) -> None:
    """score_heldout's baseline on groupings, fitted a state at a time, is heldout_metrics
    of the tabular model of every state, to the last bit; with 7-row pieces too (each held
    out piece matched against tables of 7 training rows at a time)."""
    import tesseract_mb.estimators.heldout as heldout_module
    from tesseract_mb.estimators.heldout import (
        BASELINE_METHOD,
        BASELINE_OPTIONS,
        _grouped_baseline,
        heldout_metrics,
    )

    if merge_rows is not None:
        monkeypatch.setattr(heldout_module, "MERGE_ROWS", merge_rows)

    test_rows = np.arange(data.n_samples) % 4 == 0
    train = spill(group_observations(data.subset(~test_rows), ipw=False), tmp_path / "train")
    test = group_observations(data.subset(test_rows), ipw=False)
    model = fit_model(BASELINE_METHOD, train, **BASELINE_OPTIONS)
    want = heldout_metrics(model, test, method="baseline")
    got, seconds = _grouped_baseline(train, test)
    assert seconds >= 0
    for name in ("method", "reward_rmse", "next_state_loglik", "next_state_tv", "clipped_fraction"):
        assert getattr(got, name) == getattr(want, name), name
    if merge_rows is not None:  # and the pieces' sums are those of whole states, to rounding
        monkeypatch.undo()
        whole = heldout_metrics(model, test, method="baseline")
        for name in ("reward_rmse", "next_state_loglik", "next_state_tv", "clipped_fraction"):
            assert getattr(got, name) == pytest.approx(getattr(whole, name), rel=1e-12), name


@pytest.mark.skipif(not Path("/proc/self/maps").exists(), reason="needs /proc/self/maps")
def test_rows_are_read_without_mapping_the_files(data, tmp_path: Path) -> None:
    """A range merge reads its runs' rows with plain reads: no file of theirs is mapped
    (a map's pages around every read stayed in the process), and the rows are the ones
    of the arrays; a file cut short is refused naming it."""
    obs = group_observations(data)
    half = np.arange(data.n_samples) % 2 == 0
    parts = [spill_state(group_observations(data.subset(h)).states[1], tmp_path / f"p{i}")
             for i, h in enumerate((half, ~half))]  # fmt: skip
    monkeypatch = pytest.MonkeyPatch()
    monkeypatch.setattr(stored_module, "MERGE_ROWS", 5)
    seen = []
    read = StoredStateObservations._read

    def spy(self, file, lo, hi):
        seen.append(str(tmp_path) in Path("/proc/self/maps").read_text())
        return read(self, file, lo, hi)

    monkeypatch.setattr(StoredStateObservations, "_read", spy)
    merged = merge_ranges(parts, tmp_path / "m")
    monkeypatch.undo()
    assert merged._segments is not None
    assert len(merged._segments) > 1
    assert seen
    assert not any(seen)
    assert_same_state(merged, obs.states[1])
    np.testing.assert_array_equal(merged.rows_of("coords", 3, 11), obs.states[1].coords[3:11])
    path = tmp_path / "p0" / "counts.npy"
    path.write_bytes(path.read_bytes()[:-8])
    with pytest.raises(ValueError, match="counts.npy' ends before row"):
        parts[0].rows_of("counts", 0, parts[0].n_distinct)


def test_merge_spilled_drops_the_stored_parts_files_when_asked(data, tmp_path: Path) -> None:
    half = np.arange(data.n_samples) % 2 == 0
    a = spill(group_observations(data.subset(half)), tmp_path / "a")
    b = spill(group_observations(data.subset(~half)), tmp_path / "b")
    kept = merge_spilled([a, b], tmp_path / "kept")
    assert (tmp_path / "a").exists()
    merged = merge_spilled([a, b], tmp_path / "all", drop=True)
    assert not (tmp_path / "a").exists()
    assert not (tmp_path / "b").exists()
    for x, y in zip(merged.states, kept.states, strict=True):
        assert_same_state(x, y)


def test_bad_spillers_and_parts_are_named(data, tmp_path: Path) -> None:
    from tesseract_mb.estimators.stored import Spiller
    from tesseract_mb.estimators.streaming import group_split, split_key

    with pytest.raises(ValueError, match="'threshold' parameter of Spiller"):
        Spiller(tmp_path, threshold=-1)
    with pytest.raises(TypeError, match="'spiller' parameter of group_split must be"):
        group_split([(0, data)], 0.1, split_key(0), spiller=str(tmp_path))  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="'parts' parameter of merge_spilled must not be empty"):
        merge_spilled([], tmp_path / "x")


def test_diagnostics_read_a_stored_state_a_piece_at_a_time(
    data, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The fitted model's diagnostics (smallest probability, f's range) over the observed
    joint actions read 7 rows at a time are those over them all at once: mins and maxes."""
    import tesseract_mb.estimators.model as model_module

    stored = spill(group_observations(data), tmp_path / "g")
    whole = fit_model("als", stored, reward_rank=2, transition_rank=2, rng=0).diagnostics
    monkeypatch.setattr(model_module, "MERGE_ROWS", 7)
    cut = fit_model("als", stored, reward_rank=2, transition_rank=2, rng=0).diagnostics
    assert stored.states[0].n_distinct > 7
    np.testing.assert_array_equal(cut.min_probability, whole.min_probability)
    np.testing.assert_array_equal(cut.f_range, whole.f_range)
    assert np.all(whole.f_range[:, 0] <= whole.f_range[:, 1])


def test_a_paged_state_fit_builds_its_inputs_piece_by_piece_and_fits_as_in_memory(
    data, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """Inside paged_fits, a stored state of more than one piece has its coords, values and
    counts written to the arena a piece at a time (paged_inputs); its fits are those of the
    same state in memory, to the last bit."""
    import tesseract_mb.estimators._als_problem as problem_module
    from tesseract_mb._paged import Arena
    from tesseract_mb.estimators._state_fits import _fit_cp
    from tesseract_mb.estimators.als import paged_fits

    if not Arena.available():
        pytest.skip("no MADV_DONTNEED: nothing is paged")
    obs = group_observations(data).states[1]
    stored = spill_state(obs, tmp_path / "s")
    monkeypatch.setattr(problem_module, "PIECE_ROWS", 9)
    assert problem_module.paged_inputs(obs.n_distinct, 3, lambda lo, hi: ()) is None  # not paged
    runs = []
    for target, simplex in (("reward_mean", False), ("next_freq", True)):
        plain = _fit_cp(obs, target, 2, simplex, 0.2, np.random.default_rng(4))
        with paged_fits(tmp_path):
            want = (obs.coords, getattr(obs, target), obs.counts)
            rows = functools.partial(_rows_of, want)
            built = problem_module.paged_inputs(obs.n_distinct, len(obs.shape), rows)
            assert built is not None
            assert all(Arena.holds(a) for a in built)
            for got, want in zip(
                built, (obs.coords, getattr(obs, target), obs.counts), strict=True
            ):
                np.testing.assert_array_equal(got, want)
            paged = _fit_cp(stored, target, 2, simplex, 0.2, np.random.default_rng(4))
            floats = functools.partial(_rows_of, (obs.coords + 0.5, obs.reward_mean, obs.counts))
            with pytest.raises(TypeError, match="same_kind"):  # coords are never truncated
                problem_module.paged_inputs(obs.n_distinct, len(obs.shape), floats)
        runs.append((plain, paged))
    for (a, ridge_a), (b, ridge_b) in runs:
        assert ridge_a == ridge_b
        np.testing.assert_array_equal(a.weights, b.weights)
        for f, g in zip(a.factors, b.factors, strict=True):
            np.testing.assert_array_equal(f, g)


def _rows_of(arrays, lo, hi):
    return tuple(a[lo:hi] for a in arrays)


@pytest.mark.parametrize(
    ("bad", "match"),
    [
        ("nan", "contains NaN"),
        ("negative count", "'counts' parameter"),
        ("coordinate", "must lie inside the shape"),
        ("huge", "must lie in"),
    ],
)
def test_checks_a_piece_at_a_time_catch_an_entry_in_the_last_piece(
    bad: str, match: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    """_check_problem reads 9-row pieces: a bad entry in the last one is still refused."""
    import tesseract_mb.estimators._als_problem as problem_module
    from tesseract_mb.estimators.als import _check_problem

    monkeypatch.setattr(problem_module, "PIECE_ROWS", 9)
    rng = np.random.default_rng(0)
    coords = rng.integers(0, 4, size=(40, 3)).astype(np.int64)
    values, counts = rng.random(40), np.ones(40)
    idx, y, c, _ = _check_problem(coords, values, (4, 4, 4), counts)
    assert idx is coords  # an int64 array of several pieces is checked, not copied
    if bad == "nan":
        values[-1] = np.nan
    elif bad == "negative count":
        counts[-1] = -1.0
    elif bad == "coordinate":
        coords[-1, 2] = 4
    else:
        values[-1] = 1e200
    with pytest.raises(ValueError, match=match):
        _check_problem(coords, values, (4, 4, 4), counts)


def test_the_simplex_check_a_piece_at_a_time_catches_a_row_in_the_last_piece(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    """_check_simplex reads 9-row pieces: rows summing to one pass; the last row off by
    1e-6 is refused; values without a trailing mode are refused first."""
    import tesseract_mb.estimators._als_problem as problem_module
    from tesseract_mb.estimators._als_checks import _check_simplex

    monkeypatch.setattr(problem_module, "PIECE_ROWS", 9)
    y = np.random.default_rng(1).dirichlet(np.ones(4), size=40)
    _check_simplex(y, True, True)
    _check_simplex(y * 2.0, False, True)  # not asked: nothing checked
    y[-1, 0] += 1e-6
    with pytest.raises(ValueError, match="sum to one"):
        _check_simplex(y, True, True)
    with pytest.raises(ValueError, match="trailing mode"):
        _check_simplex(y[:, 0], True, False)


def test_totals_are_summed_a_piece_at_a_time_and_equal_stored_or_not(
    data, tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """StateObservations.total in 7-row parts: a stored state's equals the in-memory one's
    to the last bit without loading a whole file, and the plain sum up to rounding; the
    Observations totals and the fits' fallbacks use it."""
    import tesseract_mb.estimators.observations as observations_module

    monkeypatch.setattr(observations_module, "TOTAL_ROWS", 7)
    obs = group_observations(data)
    stored = spill(obs, tmp_path / "g")

    def no_whole_file(self: object, name: str) -> None:
        raise AssertionError(f"{name} loaded whole")

    monkeypatch.setattr(StoredStateObservations, "_load", no_whole_file)
    for mem, st in zip(obs.states, stored.states, strict=True):
        assert mem.n_distinct > 7
        for name in ("reward_sum", "next_counts", "counts"):
            got = st.total(name)
            np.testing.assert_array_equal(got, mem.total(name))
            np.testing.assert_allclose(got, getattr(mem, name).sum(axis=0), rtol=1e-13)
    np.testing.assert_array_equal(stored.next_state_counts(), obs.next_state_counts())
    assert stored.reward_total() == obs.reward_total()
    assert obs.reward_total() == pytest.approx(float(data.rewards.sum()), rel=1e-12)
