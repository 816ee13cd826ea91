"""The compiled SPRING kernel (extra ``fast``, numba) against the numpy reference:
the same reports and the same d, s, L state, bit for bit, on random banks that
grow, lose patterns, adopt caught-up banks and carry step penalties."""

from __future__ import annotations

import numpy as np
import pytest

from torquematch.index import spring_kernel
from torquematch.index.errors import SpringError
from torquematch.index.spring import SpringBank


@pytest.fixture
def kernel_mode():
    """Restores the kernel mode after a test switched it."""
    old = spring_kernel.mode()
    yield spring_kernel.set_mode
    spring_kernel.set_mode(old)


@pytest.fixture(scope="module")
def compiled():
    pytest.importorskip("numba", reason="numba not installed (pip install torquematch[fast])")
    k = spring_kernel.load()
    if k is None:
        pytest.skip(f"the compiled kernel did not load: {spring_kernel.status()['error']}")
    return k


def _scenario(
    seed: int,
    dim: int = 3,
    ticks: int = 300,
    penalties=(0.0, 0.0, 0.4),
    p_remove: float = 0.08,
    cell_dtype=np.float64,
    values=np.float64,
    every: int = 25,
    reserve: int = 0,
) -> tuple[list, list]:
    """A bank driven through adds, removals (dead cells, compaction), catch-up
    replays adopted at the same tick, bulk catch-ups (``add_caught_up``) and
    plain steps; returns everything it reported and its live cell state every
    ``every`` ticks. ``cell_dtype``: the banks' storage; ``values``: patterns and
    frames rounded to that type (float32: what a float32 bank can hold)."""
    rng = np.random.default_rng(seed)

    def normal(*shape):
        return rng.normal(size=shape).astype(values).astype(np.float64)

    bank = SpringBank(dim, capacity=2, cell_dtype=cell_dtype, reserve=reserve)
    out, states, key, hist = [], [], 0, []
    for t in range(ticks):
        if len(bank) == 0 or rng.random() < 0.12:
            m = int(rng.integers(1, 25))
            pen = float(rng.choice(penalties))
            bank.add_pattern(key, normal(m, dim), eps=float(rng.uniform(-1, 1.5 * m)), penalty=pen)
            key += 1
        if len(bank) > 3 and rng.random() < p_remove:
            out.append(bank.remove_pattern(bank.keys[int(rng.integers(len(bank)))], flush=bool(rng.random() < 0.5)))
        if t > 30 and rng.random() < 0.1:
            tmp = SpringBank(dim, capacity=1, cells=8, cell_dtype=cell_dtype)
            for _ in range(int(rng.integers(1, 5))):
                tmp.add_pattern(key, normal(int(rng.integers(1, 25)), dim), eps=float(rng.uniform(0, 30)))
                key += 1
            xs = normal(int(rng.integers(1, 30)), dim) * 0.8
            out.append(tmp.run(xs, ts=range(t - len(xs), t)))
            bank.adopt(tmp)
        if t > 30 and rng.random() < 0.1:  # the matcher's catch-up: new patterns replayed on the stream's past
            q = int(rng.integers(1, 4))
            lengths = rng.integers(1, 25, size=q)
            n = int(rng.integers(1, 30))
            joins = np.sort(rng.integers(0, n + 1, size=q))
            ys = normal(int(lengths.sum()), dim)
            out.append(bank.add_caught_up(list(range(key, key + q)), ys, lengths, rng.uniform(0, 30, size=q),
                                          None, np.array(hist[-n:]), np.arange(t - n, t), joins))  # fmt: skip
            key += q
        x = normal(dim) * 0.8
        hist.append(x)
        out.append(bank.step(x, t))
        if t % every == 0:
            states.append(
                bank.cell_state() + bank.end_state() + bank.best_positions(3) + bank.best_positions(2, 1.5, t)
                + bank.path_scores(0.5, 0.5 + 0.1 * bank.lengths())
            )  # fmt: skip
    out.append(bank.flush())
    return out, states


@pytest.mark.parametrize("seed", range(6))
def test_compiled_kernel_equals_numpy_bit_for_bit(compiled, kernel_mode, seed):
    kernel_mode("numpy")
    ref_out, ref_states = _scenario(seed)
    kernel_mode("numba")
    out, states = _scenario(seed)
    assert sum(len(r) for r in ref_out if isinstance(r, list)) > 0  # the scenario does report
    assert out == ref_out
    for a, b in zip(ref_states, states):
        for x, y in zip(a, b):
            assert x.dtype == y.dtype and np.array_equal(x, y)


@pytest.mark.parametrize("seed", range(3))
def test_float32_cells_compiled_equals_numpy_every_tick(compiled, kernel_mode, seed):
    """A matcher's bank (float32 cells): the two kernels agree bit for bit on
    the reports and on the whole live state after every tick."""
    kw = dict(dim=30, ticks=150, cell_dtype=np.float32, values=np.float32, every=1)
    kernel_mode("numpy")
    ref_out, ref_states = _scenario(seed, **kw)
    kernel_mode("numba")
    out, states = _scenario(seed, **kw)
    assert sum(len(r) for r in ref_out if isinstance(r, list)) > 0
    assert out == ref_out and len(states) == 150
    for a, b in zip(ref_states, states):
        for x, y in zip(a, b):
            assert x.dtype == y.dtype and np.array_equal(x, y)


@pytest.mark.parametrize("mode", ["numpy", "numba"])
def test_float32_cells_change_no_bit(kernel_mode, mode):
    """Storing float32-exact values as float32 (half the memory a tick reads)
    gives the same bits as storing them as float64: the arithmetic is float64."""
    if mode == "numba":
        pytest.importorskip("numba", reason="numba not installed (pip install torquematch[fast])")
    kernel_mode(mode)
    ref_out, ref_states = _scenario(4, values=np.float32)
    out, states = _scenario(4, values=np.float32, cell_dtype=np.float32)
    assert out == ref_out
    for a, b in zip(ref_states, states):
        assert all(np.array_equal(x, y) for x, y in zip(a, b))


def test_reserved_cells_change_no_bit_and_save_the_regrowths(kernel_mode):
    """``reserve`` allocates the cells up front; compactions (the cell order,
    hence the rounding of the scan) still happen where they did without it."""
    kernel_mode("numpy")
    grow = SpringBank._alloc_cells
    calls = []

    def counted(self, cap):
        calls.append((self, cap))
        grow(self, cap)

    def main_bank(calls):  # the scenario's first bank is the one stepped (the others are catch-up banks)
        return [cap for bank, cap in calls if bank is calls[0][0]]

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(SpringBank, "_alloc_cells", counted)
        ref_out, ref_states = _scenario(5)
        plain = main_bank(calls)
        calls.clear()
        out, states = _scenario(5, reserve=20000)
    assert len(plain) > 3 and main_bank(calls) == [20000]  # regrew without, allocated once with
    assert out == ref_out
    for a, b in zip(ref_states, states):
        assert all(np.array_equal(x, y) for x, y in zip(a, b))


@pytest.mark.parametrize("cells", [np.float32, np.float64])
def test_local_costs_are_summed_in_one_fixed_order(compiled, cells):
    """numpy's ``_costs_block`` (one frame and many), a plain loop adding the
    squares column after column and the compiled ``costs``: the same bits."""
    rng = np.random.default_rng(1)
    bank = SpringBank(30, cell_dtype=cells)
    for k in range(5):
        bank.add_pattern(k, rng.normal(size=(int(rng.integers(1, 200)), 30)).astype(np.float32), eps=1.0)
    xs = rng.normal(size=(7, 30)) * rng.uniform(0.1, 100, size=(7, 1))
    for n, c0 in ((bank._n, 3), (4, 3), (9, 1)):  # one cell: numpy's reduce would sum it pairwise
        _check_costs(compiled, bank, xs, c0, n)


def _check_costs(compiled, bank, xs, c0, n):
    y = bank._yt[:, c0:n].astype(np.float64)
    block = bank._costs_block(xs, c0, n)
    for f, x in enumerate(xs):
        acc = (y[0] - x[0]) ** 2
        for k in range(1, 30):
            acc = acc + (y[k] - x[k]) ** 2
        want = np.sqrt(acc)
        got = np.empty(n - c0)
        compiled.costs(bank._yt, x, c0, n, got)
        assert np.array_equal(block[f], want) and np.array_equal(got, want)
        assert np.array_equal(bank._costs_block(x[None, :], c0, n)[0], want)


@pytest.mark.parametrize("mode", ["numpy", "numba"])
def test_a_replay_equals_stepping_frame_by_frame(kernel_mode, mode):
    """``run`` (the catch-up replay, costs of a chunk of frames at once or
    inside the compiled loop) gives the bits of ``step`` one frame at a time."""
    if mode == "numba":
        pytest.importorskip("numba", reason="numba not installed (pip install torquematch[fast])")
    kernel_mode(mode)
    rng = np.random.default_rng(2)
    banks = [SpringBank(30, cell_dtype=np.float32) for _ in range(2)]
    for k in range(6):
        y = rng.normal(size=(int(rng.integers(5, 60)), 30)).astype(np.float32)
        for b in banks:
            b.add_pattern(k, y, eps=float(6 * len(y)), penalty=0.1 * (k % 2))
    xs = (rng.normal(size=(90, 30)) * 0.5).astype(np.float32).astype(np.float64)
    got = banks[0].run(xs, ts=range(90))
    want = [mt for t, x in enumerate(xs) for mt in banks[1].step(x, t)]
    assert got == want and len(got) > 0
    assert all(np.array_equal(a, b) for a, b in zip(banks[0].cell_state(), banks[1].cell_state()))


def test_a_float32_bank_refuses_values_it_cannot_hold():
    bank = SpringBank(2, cell_dtype=np.float32)
    bank.add_pattern("ok", np.array([[0.5, 1.25]]), eps=1.0)  # exact in float32
    with pytest.raises(SpringError, match="float32"):
        bank.add_pattern("no", np.array([[0.1, 1.0]]), eps=1.0)
    with pytest.raises(SpringError, match="float32"):
        bank.add_patterns(["a", "b"], np.array([[0.5, 0.5], [1 / 3, 0.0]]), [1, 1], [1.0, 1.0])
    with pytest.raises(SpringError, match="float32 cells into one of float64"):
        SpringBank(2).adopt(bank)
    with pytest.raises(SpringError, match="cell_dtype"):
        SpringBank(2, cell_dtype=np.int64)
    assert bank.keys == ["ok"]


def test_the_kernel_warm_up_stays_in_bounds(tmp_path):
    """Loading the compiled kernel calls each function once on tiny arrays;
    with numba's bounds checks on (and a fresh cache: compiled anew) no call
    may index out of bounds (the warm-up once shared one array as pattern
    start and path length: the second call wrote past a 1-cell array)."""
    pytest.importorskip("numba", reason="numba not installed (pip install torquematch[fast])")
    import os
    import subprocess
    import sys

    code = "from torquematch.index import spring_kernel as k\nk.load()\nprint(k.status())\n"
    env = dict(os.environ, NUMBA_BOUNDSCHECK="1", NUMBA_CACHE_DIR=str(tmp_path))
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=600, env=env)
    assert out.returncode == 0, out.stderr
    assert "'compiled': True" in out.stdout, out.stdout


def test_kernels_can_be_switched_between_ticks(compiled, kernel_mode):
    kernel_mode("numpy")
    ref_out, ref_states = _scenario(7)
    # alternate the kernel every tick: the state each leaves is the other's input
    modes = iter(["numba", "numpy"] * 1000)
    step = SpringBank.step

    def alternating(self, x, t):
        kernel_mode(next(modes))
        return step(self, x, t)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(SpringBank, "step", alternating)
        out, states = _scenario(7)
    assert out == ref_out
    for a, b in zip(ref_states, states):
        assert all(np.array_equal(x, y) for x, y in zip(a, b))


def test_numpy_mode_never_uses_the_compiled_kernel(kernel_mode):
    kernel_mode("numpy")
    assert spring_kernel.get() is None
    assert spring_kernel.status()["mode"] == "numpy"


def test_unknown_mode_is_a_clear_error(kernel_mode, monkeypatch):
    with pytest.raises(SpringError, match="kernel mode 'gpu'"):
        kernel_mode("gpu")
    monkeypatch.setattr(spring_kernel, "_mode", None)
    monkeypatch.setenv("TORQUEMATCH_KERNEL", "fortran")
    with pytest.raises(SpringError, match="TORQUEMATCH_KERNEL='fortran'"):
        spring_kernel.mode()


def test_numba_mode_without_numba_is_a_clear_error(kernel_mode, monkeypatch):
    monkeypatch.setattr(spring_kernel, "_kernel", None)
    monkeypatch.setattr(spring_kernel, "_error", "ModuleNotFoundError: No module named 'numba'")
    kernel_mode("numba")
    with pytest.raises(SpringError, match="unavailable"):
        spring_kernel.get()
    kernel_mode("auto")
    assert spring_kernel.get() is None  # auto falls back to numpy


@pytest.mark.parametrize("room", [True, False])
def test_adopt_as_one_block_equals_pattern_by_pattern(room):
    """The block copy of ``adopt`` (a catch-up bank, room to spare) leaves the
    same cells, slots and SPRING state as adopting pattern by pattern."""
    rng = np.random.default_rng(3)

    def live():
        bank = SpringBank(4, capacity=64 if room else 2, cells=4096 if room else 8)
        for k in range(6):
            bank.add_pattern(k, rng.normal(size=(int(rng.integers(2, 30)), 4)), eps=20.0)
        bank.remove_pattern(2)  # dead cells and a swapped slot
        return bank

    state = rng.bit_generator.state
    banks = []
    for each in (False, True):
        rng.bit_generator.state = state
        bank = live()
        xs = rng.normal(size=(40, 4))
        bank.run(xs[:30], ts=range(30))
        tmp = SpringBank(4, capacity=2)
        for k in range(10, 14):
            tmp.add_pattern(k, rng.normal(size=(int(rng.integers(2, 30)), 4)), eps=15.0, penalty=0.2 * (k % 2))
        tmp.run(xs[:30], ts=range(30))
        (bank._adopt_each if each else bank.adopt)(tmp)
        banks.append((bank, bank.run(xs[30:], ts=range(30, 40))))
    (a, ra), (b, rb) = banks
    assert ra == rb and a.keys == b.keys and a._n == b._n
    for name in ("_y", *SpringBank._CELL):
        assert np.array_equal(getattr(a, name)[: a._n], getattr(b, name)[: b._n]), name
    for name in SpringBank._SLOT:
        assert np.array_equal(getattr(a, name)[: len(a)], getattr(b, name)[: len(b)]), name


@pytest.mark.parametrize("seed", range(4))
def test_squeezing_dead_cells_changes_no_bit(kernel_mode, seed):
    """Dropping dead cells between ticks (``_squeeze``, live cells keep their
    order) gives every report and d, s, L exactly as leaving them in place
    (the layout the bank had before squeezing existed)."""
    kernel_mode("numpy")
    squeeze = SpringBank._squeeze
    calls = []

    def counted(self):
        calls.append(self._n_dead)
        squeeze(self)

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(SpringBank, "_SQUEEZE_MIN", 4)
        mp.setattr(SpringBank, "_squeeze", lambda self: None)
        ref_out, ref_states = _scenario(seed, ticks=400, penalties=(0.0,), p_remove=0.25)
        mp.setattr(SpringBank, "_squeeze", counted)
        out, states = _scenario(seed, ticks=400, penalties=(0.0,), p_remove=0.25)
    assert calls  # it did squeeze
    assert out == ref_out
    for a, b in zip(ref_states, states):
        assert all(x.dtype == y.dtype and np.array_equal(x, y) for x, y in zip(a, b))


@pytest.mark.parametrize("mode", ["numpy", "numba"])
def test_best_positions_with_warp_limit_equals_the_padded_formula(kernel_mode, mode):
    """``best_positions(min_path, max_warp, tick)`` as the matcher's ``best``
    computed it from the padded ``state()``."""
    if mode == "numba":
        pytest.importorskip("numba", reason="numba not installed (pip install torquematch[fast])")
    kernel_mode(mode)
    rng = np.random.default_rng(5)
    bank = SpringBank(3)
    for k in range(12):
        bank.add_pattern(k, rng.normal(size=(int(rng.integers(1, 40)), 3)), eps=-1.0)
    xs = rng.normal(size=(60, 3))
    bank.run(xs, ts=range(60))
    d, start, ln, _ = bank.state()
    cells = np.arange(1, d.shape[1] + 1)
    n = 59 - start + 1
    valid = (ln >= 8) & np.isfinite(d) & (n * 2.0 >= cells) & (cells * 2.0 >= n)
    with np.errstate(invalid="ignore", divide="ignore"):
        per_cell = np.where(valid, d / np.maximum(ln, 1), np.inf)
    pos = np.argmin(per_cell, axis=1)
    i, score, st = bank.best_positions(8, 2.0, 59)
    assert np.array_equal(i, pos) and np.array_equal(score, per_cell[np.arange(len(pos)), pos])
    assert np.isfinite(score).sum() >= 6 and np.isinf(score).any()  # both kinds occur
    with pytest.raises(SpringError, match="tick"):
        bank.best_positions(8, 2.0)


def test_numba_is_not_imported_before_the_first_tick():
    """`serve` is ready before any SPRING tick: importing the daemon and
    filling a bank must not import numba (its import and compile would delay
    the ready line); the first tick starts loading it in the background."""
    import subprocess
    import sys

    code = (
        "import sys, numpy as np\n"
        "import torquematch.stream.daemon, torquematch.stream.cli\n"
        "from torquematch.index.spring import SpringBank\n"
        "b = SpringBank(2); b.add_pattern('a', np.zeros((3, 2)), eps=1.0)\n"
        "print('numba' in sys.modules)\n"
    )
    env = {k: v for k, v in __import__("os").environ.items() if k != "TORQUEMATCH_KERNEL"}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120, env=env)
    assert out.returncode == 0, out.stderr
    assert out.stdout.strip() == "False"


@pytest.mark.parametrize("order", ["ascending", "slot"])
@pytest.mark.parametrize("cells", [np.float64, np.float32])
def test_compiled_cell_move_equals_numpy(compiled, kernel_mode, order, cells):
    """``_keep_cells`` (a squeeze: ascending cells; a compaction: cells in slot
    order) leaves every per-cell array, free cells included, as numpy's."""
    import copy

    rng = np.random.default_rng(5)
    bank = SpringBank(3, capacity=2, cell_dtype=cells)
    for k in range(8):
        bank.add_pattern(k, rng.normal(size=(int(rng.integers(2, 20)), 3)).astype(cells), eps=5.0, penalty=0.1 * k)
    bank.run(rng.normal(size=(12, 3)), ts=range(12))
    bank.remove_patterns([1, 5, 2])  # dead cells and swapped slots: slot order is not cell order
    if order == "ascending":
        idx = np.flatnonzero(~bank._dead[: bank._n])
    else:
        idx = bank._cells(np.arange(len(bank)))
        assert (np.diff(idx) < 0).any()
    banks = []
    for mode in ("numpy", "numba"):
        kernel_mode(mode)
        b = copy.deepcopy(bank)
        b._keep_cells(idx)
        banks.append(b)
    a, b = banks
    assert np.array_equal(a._yt, b._yt)
    for name in SpringBank._CELL:
        assert np.array_equal(getattr(a, name), getattr(b, name)), name


@pytest.mark.parametrize("mode", ["numpy", "numba"])
def test_unchecked_catch_up_equals_add_caught_up(compiled, kernel_mode, mode):
    """The matcher's unchecked ``_add_caught_up`` (under numba: every join group
    in one ``run_joins`` call) reports and leaves the bank as the checked
    ``add_caught_up`` under numpy (one replay per join group), bit for bit,
    with float32 cells, step penalties, dead cells and equal joins."""
    rng = np.random.default_rng(9)
    dim = 4
    stream = rng.normal(size=(120, dim)).astype(np.float32).astype(np.float64)
    banks = []
    reports = []
    for m_, method in (("numpy", "add_caught_up"), (mode, "_add_caught_up")):
        kernel_mode(m_)
        rng = np.random.default_rng(10)
        bank = SpringBank(dim, capacity=2, cell_dtype=np.float32)
        out, key = [], 0
        for t, x in enumerate(stream):
            if t >= 10 and rng.random() < 0.3:
                q = int(rng.integers(1, 6))
                m = rng.integers(1, 20, size=q).astype(np.int64)
                ys = rng.normal(size=(int(m.sum()), dim)).astype(np.float32)
                eps = rng.uniform(0.5, 2.0, size=q) * m
                pen = rng.choice([0.0, 0.3], size=q)
                joins = np.sort(rng.integers(0, 11, size=q)).astype(np.int64)
                ticks = np.arange(t - 10, t)
                keys = list(range(key, key + q))
                key += q
                out.append(getattr(bank, method)(keys, ys, m, eps, pen, stream[t - 10 : t], ticks, joins))
            if len(bank) > 6 and rng.random() < 0.3:
                bank.remove_patterns([bank.keys[int(i)] for i in rng.choice(len(bank), size=2, replace=False)])
            out.append(bank.step(x, t))
        banks.append(bank)
        reports.append(out)
    assert reports[0] == reports[1]
    assert sum(len(r) for r in reports[0]) > 0  # the scenario does report
    a, b = banks
    assert a.keys == b.keys and a._n == b._n
    assert np.array_equal(a._yt, b._yt)
    live = ~a._dead
    for name in (*SpringBank._CELL, *SpringBank._SLOT):
        # numba leaves a dead cell's s and L as they were (numpy overwrites them): only live cells count
        x, y = getattr(a, name), getattr(b, name)
        assert np.array_equal(x[live], y[live]) if name in ("_s", "_len") else np.array_equal(x, y), name


@pytest.mark.parametrize("mode", ["numpy", "numba"])
def test_catch_up_over_no_frames_adds_the_patterns_in_both_kernels(mode):
    """No past frames given flat (``np.zeros(0)``): nothing to replay, the patterns join, no error
    (the compiled replay took only a (T, D) layout and raised after the patterns were added)."""
    if mode == "numba":
        pytest.importorskip("numba")
    old = spring_kernel.mode()
    try:
        spring_kernel.set_mode(mode)
        b = SpringBank(dim=2)
        b.add_pattern("a", np.zeros((3, 2)), 1.0)
        b.step(np.zeros(2), 0)
        assert b.add_caught_up(["b"], np.zeros((2, 2)), [2], [1.0], None, np.zeros(0), [], [0]) == []
        assert list(b._keys) == ["a", "b"]
    finally:
        spring_kernel.set_mode(old)


@pytest.mark.parametrize("cells", [np.float64, np.float32])
def test_compiled_best_ends_equals_numpys_bit_for_bit(compiled, kernel_mode, cells):
    """The calibration's best_ends, compiled, gives numpy's distances bit for bit: patterns of
    mixed lengths (padded groups, a one-frame pattern), step penalties on some, a removed pattern,
    and long patterns whose group's frames go in two chunks (the state carried between them)."""
    rng = np.random.default_rng(21)
    bank = SpringBank(4, cell_dtype=cells)
    lengths = [5, 12, 1, 30, 7, 7, 19] + [int(m) for m in rng.integers(200, 320, size=66)]
    for k, m in enumerate(lengths):
        y = rng.normal(size=(m, 4)).astype(cells).astype(np.float64)  # exact in the bank's cells
        bank.add_pattern(k, y, eps=-1.0, penalty=0.4 if k % 3 == 1 else 0.0)
    bank.remove_pattern(3)
    xs = rng.normal(size=(300, 4))
    got = {}
    for mode in ("numpy", "numba"):
        kernel_mode(mode)
        got[mode] = [bank.best_ends(xs), bank.best_ends(xs, group=5)]
    for a, b in zip(got["numpy"], got["numba"]):
        assert np.isfinite(a).all() and len(a) == len(lengths) - 1
        assert a.tobytes() == b.tobytes()


def test_housekeeping_says_no_work_while_a_dead_cell_carries_a_penalty():
    """The squeeze declines when a removed pattern had a step penalty (its dead cells would change
    the scan): housekeeping then reports no work, and drops the cells once no penalty is left."""
    rng = np.random.default_rng(3)
    for pen, want in ((0.5, False), (0.0, True)):
        bank = SpringBank(2)
        bank.defer_squeeze = True
        for k in range(12):
            bank.add_pattern(k, rng.normal(size=(20, 2)), eps=-1.0, penalty=pen)
        for k in range(8):
            bank.remove_pattern(k)
        n0 = bank._n
        assert bank.housekeeping() is want
        assert (bank._n < n0) is want
