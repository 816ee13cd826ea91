"""SPRING bank against a plain-Python transcription of the ICDE 2007 pseudo code,
with each kernel: numpy (the reference) and the compiled one (extra ``fast``,
skipped with a reason without numba)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from torquematch.index import spring_kernel
from torquematch.index.errors import TorquematchError
from torquematch.index.spring import Match, SpringBank, SpringError


@pytest.fixture(autouse=True, params=["numpy", "numba"])
def kernel(request):
    """Every test of this module once per SPRING kernel."""
    if request.param == "numba":
        pytest.importorskip("numba", reason="numba not installed (pip install torquematch[fast])")
        if spring_kernel.load() is None:
            pytest.skip(f"the compiled kernel did not load: {spring_kernel.status()['error']}")
    old = spring_kernel.set_mode(request.param)
    yield request.param
    spring_kernel.set_mode(old)


class ReferenceSpring:
    """One pattern, loops only: Sakurai et al. 2007, Fig. 'SPRING', plus
    path-length bookkeeping (which follows the same predecessor as s)."""

    def __init__(self, pattern: np.ndarray, eps: float, penalty: float = 0.0):
        self.y = [np.asarray(r, dtype=float) for r in pattern]
        self.m = len(self.y)
        self.eps = eps
        self.pen = penalty  # added to non-diagonal steps (0: the paper)
        self.d = [math.inf] * (self.m + 1)  # d[0] is the star cell
        self.s = [0] * (self.m + 1)
        self.ln = [0] * (self.m + 1)
        self.d_min = math.inf
        self.t_s = self.t_e = self.l_min = 0

    def step(self, x: np.ndarray, t: int) -> list[tuple[float, int, int, int]]:
        x = np.asarray(x, dtype=float)
        nd, ns, nl = [0.0], [t], [0]
        for i in range(1, self.m + 1):
            c = math.sqrt(sum((a - b) ** 2 for a, b in zip(x, self.y[i - 1])))
            # the star nd[0] is a start, not a step: no penalty
            hor = nd[i - 1] + (self.pen if i > 1 else 0.0)
            best = min(hor, self.d[i] + self.pen, self.d[i - 1])
            if hor == best:
                src_s, src_l = ns[i - 1], nl[i - 1]
            elif self.d[i] + self.pen == best:
                src_s, src_l = self.s[i], self.ln[i]
            else:
                src_s, src_l = self.s[i - 1], self.ln[i - 1]
            nd.append(c + best)
            ns.append(src_s)
            nl.append(src_l + 1)
        out = []
        if self.d_min <= self.eps and self.d_min < math.inf:  # (eps may be inf)
            if all(nd[i] >= self.d_min or ns[i] > self.t_e for i in range(1, self.m + 1)):
                out.append((self.d_min, self.t_s, self.t_e, self.l_min))
                self.d_min = math.inf
                for i in range(1, self.m + 1):
                    if ns[i] <= self.t_e:
                        nd[i] = math.inf
        if nd[self.m] <= self.eps and nd[self.m] < self.d_min:
            self.d_min, self.t_s, self.t_e, self.l_min = nd[self.m], ns[self.m], t, nl[self.m]
        nd[0] = math.inf  # d(t-1, 0) is used only through the star of the next tick
        self.d, self.s, self.ln = nd, ns, nl
        return out


def _compare_run(patterns, eps, stream, exact, add_at=None, rtol=1e-9, penalty=None):
    """Run bank and references side by side; assert identical reports and
    columns at every tick. ``add_at[k]`` = tick at which pattern k enters."""
    add_at = add_at or [0] * len(patterns)
    penalty = penalty or [0.0] * len(patterns)
    bank = SpringBank(stream.shape[1], capacity=2, exact_cost=exact)
    refs: dict[int, ReferenceSpring] = {}
    n_reports = 0
    for t, x in enumerate(stream):
        for k, p in enumerate(patterns):
            if add_at[k] == t:
                bank.add_pattern(k, p, eps[k], penalty[k])
                refs[k] = ReferenceSpring(p, eps[k], penalty[k])
        got = bank.step(x, t)
        want = {k: r.step(x, t) for k, r in refs.items()}
        got_by_key: dict[int, list] = {}
        for mt in got:
            got_by_key.setdefault(mt.key, []).append(mt)
        for k, reps in want.items():
            g = got_by_key.get(k, [])
            assert len(g) == len(reps), f"tick {t} pattern {k}: {g} vs {reps}"
            for mt, (dist, ts, te, ln) in zip(g, reps):
                assert (mt.t_start, mt.t_end, mt.path_length) == (ts, te, ln)
                assert mt.distance == pytest.approx(dist, rel=rtol)
            n_reports += len(reps)
        for k, r in refs.items():
            d, s, ln = bank.column(k)
            ref_d = np.array(r.d[1:])
            fin = np.isfinite(ref_d)
            assert np.array_equal(np.isfinite(d), fin), f"tick {t} pattern {k}"
            np.testing.assert_allclose(d[fin], ref_d[fin], rtol=rtol)
            np.testing.assert_array_equal(s[fin], np.array(r.s[1:])[fin])
            np.testing.assert_array_equal(ln[fin], np.array(r.ln[1:])[fin])
    return n_reports


@pytest.mark.parametrize("exact", [True, False])
def test_matches_reference_on_random_sequences(exact):
    rng = np.random.default_rng(1)
    dim = 3
    lengths = [1, 4, 7, 12, 20]
    patterns = [rng.normal(size=(m, dim)) for m in lengths]
    stream = rng.normal(size=(160, dim))
    # eps near the typical whole-pattern cost so that some, not all, ticks report
    eps = [1.2 * m for m in lengths]
    n = _compare_run(patterns, eps, stream, exact, rtol=1e-9 if exact else 1e-7)
    assert n > 10  # the report rule was really exercised


def test_matches_reference_on_feature_like_data_with_late_patterns():
    """Smooth 30-D random walks (like scaled pose features), patterns taken
    from warped pieces of the stream, some added while the stream runs."""
    rng = np.random.default_rng(2)
    dim = 30
    stream = np.cumsum(rng.normal(scale=0.2, size=(220, dim)), axis=0)
    patterns, eps = [], []
    for start, m in [(20, 25), (90, 40), (150, 18), (5, 60)]:
        idx = np.linspace(start, start + 1.3 * m, m).astype(int)
        patterns.append(stream[idx] + rng.normal(scale=0.05, size=(m, dim)))
        eps.append(0.8 * m)
    n = _compare_run(patterns, eps, stream, exact=False, add_at=[0, 30, 100, 0], rtol=1e-7)
    assert n >= 3


def test_embedded_pattern_found_in_noise():
    rng = np.random.default_rng(3)
    dim = 8
    pattern = np.cumsum(rng.normal(size=(30, dim)), axis=0)
    noise = rng.normal(scale=3.0, size=(300, dim)) + 10.0
    # time-warped copy (1.5x slower) inserted at ticks 120..164
    warped = pattern[np.linspace(0, 29, 45).round().astype(int)]
    stream = noise.copy()
    stream[120:165] = warped + rng.normal(scale=0.05, size=warped.shape)
    bank = SpringBank(dim)
    bank.add_pattern("p", pattern, eps=0.5 * 30)
    got = bank.run(stream) + bank.flush()
    assert len(got) == 1
    mt = got[0]
    assert abs(mt.t_start - 120) <= 1 and abs(mt.t_end - 164) <= 1
    assert mt.path_length >= 45
    assert mt.normalized < 0.35  # noise 0.05 x sqrt(8) per cell, 45 cells / 30


def test_reports_are_disjoint_and_repeats_found():
    rng = np.random.default_rng(4)
    dim = 4
    pattern = rng.normal(size=(10, dim))
    pieces, truth, t = [], [], 0
    for _k in range(6):
        gap = rng.normal(scale=2.0, size=(int(rng.integers(3, 15)), dim)) + 5
        pieces.append(gap)
        t += len(gap)
        pieces.append(pattern + rng.normal(scale=0.05, size=pattern.shape))
        truth.append((t, t + 9))
        t += 10
    stream = np.concatenate(pieces)
    bank = SpringBank(dim)
    bank.add_pattern(0, pattern, eps=0.3 * 10)
    got = bank.run(stream) + bank.flush()
    spans = sorted((mt.t_start, mt.t_end) for mt in got)
    for (_a0, a1), (b0, _b1) in zip(spans, spans[1:]):
        assert a1 < b0
    assert len(spans) == len(truth)
    for (s0, s1), (u0, u1) in zip(spans, truth):
        assert abs(s0 - u0) <= 1 and abs(s1 - u1) <= 1


def test_remove_and_readd_starts_fresh():
    rng = np.random.default_rng(5)
    dim = 5
    pats = [rng.normal(size=(m, dim)) for m in (6, 15, 9)]
    stream = rng.normal(size=(80, dim))
    bank = SpringBank(dim, capacity=1)
    for k, p in enumerate(pats):
        bank.add_pattern(k, p, eps=np.inf)
    bank.run(stream[:40])
    bank.remove_pattern(0)  # swap-remove moves pattern 2 into slot 0
    assert bank.keys == [2, 1]
    bank.add_pattern(0, pats[0], eps=np.inf)
    ref = ReferenceSpring(pats[0], np.inf)
    # pattern 2 has been running since tick 0: replay its reference from scratch
    ref2 = ReferenceSpring(pats[2], np.inf)
    for t, x in enumerate(stream[:40]):
        ref2.step(x, t)
    for t in range(40, 80):
        bank.step(stream[t], t)
        ref.step(stream[t], t)
        ref2.step(stream[t], t)
        for key, r in ((0, ref), (2, ref2)):
            d, s, _ = bank.column(key)
            np.testing.assert_allclose(d, r.d[1:], rtol=1e-8)
            np.testing.assert_array_equal(s, r.s[1:])
    # entered at tick 40: no path may start before it
    assert bank.column(0)[1].min() >= 40


def test_adopt_equals_running_from_history():
    rng = np.random.default_rng(6)
    dim = 6
    pat = rng.normal(size=(12, dim))
    stream = rng.normal(size=(60, dim))
    live = SpringBank(dim)
    live.add_pattern("a", pat, eps=np.inf)
    live.run(stream[:30])
    late = SpringBank(dim)
    late.add_pattern("b", pat, eps=np.inf)
    late.run(stream[10:30], ts=range(10, 30))
    live.adopt(late)
    live.run(stream[30:], ts=range(30, 60))
    full = SpringBank(dim)
    full.add_pattern("b", pat, eps=np.inf)
    full.run(stream[10:], ts=range(10, 60))
    for got, want in zip(live.column("b"), full.column("b")):
        np.testing.assert_allclose(got, want)


def test_adopt_of_a_squeezed_bank_lays_the_cells_out_as_one_by_one():
    """A bank whose patterns were swap-removed and whose dead cells were then
    squeezed out has no dead cells but its cells out of slot order: adopting
    it must still give the layout (hence the rounding) of adopting pattern by
    pattern (``_adopt_each``)."""
    rng = np.random.default_rng(11)
    dim = 4
    stream = rng.normal(size=(30, dim))
    pats = [rng.normal(size=(40, dim)) for _ in range(4)]
    host_pat = rng.normal(size=(6, dim))

    def squeezed() -> SpringBank:
        b = SpringBank(dim)
        for key, pat in enumerate(pats):
            b.add_pattern(key, pat, eps=np.inf)
        b.run(stream[:5])
        b.remove_patterns([0, 1])  # swap-removes: slot 0 now holds pattern 3, whose cells come last
        for t in range(5, 8):  # 80 of 160 cells dead: the next tick squeezes them out
            b.step(stream[t], t)
        return b

    other = squeezed()
    assert other._n_dead == 0 and other._start[0] > other._start[1]
    host = [SpringBank(dim), SpringBank(dim)]
    for b in host:
        b.add_pattern("h", host_pat, eps=np.inf)
        b.run(stream[:8])
    host[0].adopt(other)
    host[1]._adopt_each(squeezed())
    for b in host:
        b.run(stream[8:], ts=range(8, 30))
    np.testing.assert_array_equal(host[0]._start[:3], host[1]._start[:3])
    for key in (2, 3, "h"):
        for got, want in zip(host[0].column(key), host[1].column(key)):
            np.testing.assert_array_equal(got, want)


def test_flush_and_pending():
    dim = 2
    pat = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 2.0]])
    bank = SpringBank(dim)
    bank.add_pattern("p", pat, eps=0.5)
    got = bank.run(np.array([[5.0, 5.0], [0.0, 0.0], [1.0, 1.0], [2.0, 2.0]]))
    assert got == []  # the path could still improve: pending, not reported
    pend = bank.pending("p")
    assert pend is not None and (pend.t_start, pend.t_end) == (1, 3)
    assert pend.distance == pytest.approx(0.0, abs=1e-6)
    out = bank.flush()
    assert [(m.t_start, m.t_end) for m in out] == [(1, 3)]
    assert bank.pending("p") is None and bank.flush() == []


def test_best_positions_tracks_progress():
    rng = np.random.default_rng(7)
    dim = 10
    pat = np.cumsum(rng.normal(size=(40, dim)), axis=0)
    bank = SpringBank(dim)
    bank.add_pattern(0, pat, eps=np.inf)
    bank.run(rng.normal(size=(5, dim)) + 50)
    for i in range(25):
        bank.step(pat[i], 5 + i)
    pos, score, start = bank.best_positions(min_path_length=5)
    assert pos[0] == 24 and start[0] == 5 and score[0] < 1e-6


def test_bad_input_is_reported_clearly():
    bank = SpringBank(3)
    with pytest.raises(SpringError, match="shape"):
        bank.add_pattern("a", np.zeros((4, 2)), 1.0)
    with pytest.raises(SpringError, match="NaN"):
        bank.add_pattern("a", np.full((4, 3), np.nan), 1.0)
    bank.add_pattern("a", np.zeros((4, 3)), 1.0)
    with pytest.raises(SpringError, match="already"):
        bank.add_pattern("a", np.zeros((4, 3)), 1.0)
    bank.step(np.zeros(3), 5)
    with pytest.raises(SpringError, match="does not follow"):
        bank.step(np.zeros(3), 5)
    with pytest.raises(SpringError, match="NaN"):
        bank.step(np.array([0.0, np.nan, 0.0]), 6)
    with pytest.raises(SpringError, match=r"shape \(3,\)"):
        bank.step(np.zeros(4), 7)
    with pytest.raises(SpringError, match="no pattern"):
        bank.remove_pattern("zzz")
    assert issubclass(SpringError, TorquematchError)
    assert isinstance(Match("k", 1.0, 0, 1, 2, 2).normalized, float)


def test_tie_order_matches_reference_on_integer_data():
    """1-D integer data: costs and sums are exact, so ties are everywhere and
    the predecessor order (horizontal, vertical, diagonal) decides s and L."""
    rng = np.random.default_rng(8)
    patterns = [rng.integers(0, 3, size=(m, 1)).astype(float) for m in (2, 3, 5, 8)]
    stream = rng.integers(0, 3, size=(150, 1)).astype(float)
    n = _compare_run(patterns, [0.0, 1.0, 2.0, 3.0], stream, exact=True, rtol=0)
    assert n > 20


def test_step_penalty_matches_reference():
    rng = np.random.default_rng(9)
    dim = 4
    lengths = [3, 9, 16]
    patterns = [rng.normal(size=(m, dim)) for m in lengths]
    stream = rng.normal(size=(150, dim))
    n = _compare_run(patterns, [2.0 * m for m in lengths], stream, exact=False, rtol=1e-7, penalty=[0.3, 1.0, 0.0])
    assert n > 5
    # integer data and penalty: exact ties, exact arithmetic
    patterns = [rng.integers(0, 3, size=(m, 1)).astype(float) for m in (2, 5, 8)]
    stream = rng.integers(0, 3, size=(120, 1)).astype(float)
    n = _compare_run(patterns, [1.0, 3.0, 4.0], stream, exact=True, rtol=0, penalty=[1.0, 1.0, 2.0])
    assert n > 10


def test_step_penalty_keeps_pattern_from_squeezing():
    """Without a penalty a 30-frame pattern matches a 6-frame piece of the
    stream cheaply; with one, that path pays for its >= 24 non-diagonal
    steps and no longer passes eps, while an unwarped copy still does."""
    rng = np.random.default_rng(10)
    dim = 3
    pattern = np.cumsum(rng.normal(size=(30, dim)), axis=0)
    far = np.full((20, dim), 50.0)
    stream = np.concatenate([far, pattern[::5], far, pattern + 0.05, far])
    found = {}
    for pen in (0.0, 1.0):
        bank = SpringBank(dim)
        bank.add_pattern(0, pattern, eps=50.0, penalty=pen)
        found[pen] = [(m.t_start, m.t_end, m.distance) for m in bank.run(stream) + bank.flush()]
    squeezed = [f for f in found[0.0] if f[1] - f[0] + 1 <= 6]
    assert len(squeezed) == 1 and squeezed[0][0] == 20
    assert [(a, b) for a, b, _ in found[1.0]] == [(46, 75)]  # only the full-length copy
    assert found[1.0][0][2] == pytest.approx(0.05 * math.sqrt(dim) * 30, rel=1e-6)


@pytest.mark.parametrize("penalty", [0.0, 0.4])
def test_best_ends_equals_the_minimum_end_distance_of_step(penalty):
    """best_ends (the calibration's d-only recurrence) is min_t d(t, m) of
    the full SPRING step, from a fresh start, and leaves the bank alone."""
    rng = np.random.default_rng(11)
    bank = SpringBank(3)
    for k, m in enumerate((5, 12, 1, 30)):
        bank.add_pattern(k, rng.normal(size=(m, 3)), eps=-1.0, penalty=penalty)
    xs = rng.normal(size=(40, 3))
    got = bank.best_ends(xs)
    ref = SpringBank(3)
    for k in bank.keys:
        d, _, _ = bank.column(k)
        ref.add_pattern(k, bank.pattern(k), eps=-1.0, penalty=penalty)
    want = np.full(4, np.inf)
    for t, x in enumerate(xs):
        ref.step(x, t)
        want = np.minimum(want, ref.end_state()[0])
    assert np.allclose(got, want, rtol=1e-12, atol=1e-12)
    assert np.allclose(bank.best_ends(xs, group=3), want, rtol=1e-12, atol=1e-12)  # groups of similar length
    assert bank.t_last is None and np.all(np.isinf(bank.state()[0]))


def test_best_ends_many_is_best_ends_of_each_query_bit_for_bit():
    """best_ends_many (each group's cells gathered once for many queries) gives every query's
    best_ends exactly, in query order, queries of different lengths (one frame, two chunks)."""
    rng = np.random.default_rng(5)
    bank = SpringBank(3)
    for k, m in enumerate([4, 9, 1, 25, 60, 7]):
        bank.add_pattern(k, rng.normal(size=(m, 3)), eps=-1.0, penalty=0.3 if k % 2 else 0.0)
    xss = [rng.normal(size=(n, 3)) for n in (1, 37, 80)]
    many = bank.best_ends_many(xss, group=2)
    assert many.shape == (3, 6) and np.isfinite(many).all()
    for q, xs in enumerate(xss):
        assert many[q].tobytes() == bank.best_ends(xs, group=2).tobytes()
    assert bank.best_ends_many([]).shape == (0, 6)
    with pytest.raises(SpringError, match="NaN"):
        bank.best_ends_many([xss[0], np.full((2, 3), np.nan)])


def test_flat_cells_survive_many_removals_and_compaction():
    """Patterns of mixed lengths added and removed at random (dead cells,
    compaction, regrowth) evolve exactly as each pattern alone in a fresh bank
    started at the same tick."""
    rng = np.random.default_rng(14)
    dim = 4
    stream = np.cumsum(rng.normal(scale=0.3, size=(300, dim)), axis=0)
    bank = SpringBank(dim, capacity=2)
    born: dict[int, int] = {}
    pats: dict[int, np.ndarray] = {}
    key = 0
    for t, x in enumerate(stream):
        if rng.random() < 0.3:
            m = int(rng.integers(1, 40))
            pats[key] = stream[max(0, t - m) : max(0, t - m) + m] + rng.normal(scale=0.05, size=(m, dim))
            if len(pats[key]) == 0:
                pats[key] = rng.normal(size=(1, dim))
            bank.add_pattern(key, pats[key], eps=0.5 * len(pats[key]), penalty=0.1)
            born[key] = t
            key += 1
        if len(bank) > 3 and rng.random() < 0.3:
            gone = bank.keys[int(rng.integers(len(bank)))]
            bank.remove_pattern(gone)
            del born[gone]
        bank.step(x, t)
    assert key > 60 and len(bank) >= 1
    d_all, s_all, ln_all, m_all = bank.state()
    dd, ss, _, slot, pos = bank.cell_state()
    assert dd.size == bank.n_cells == int(m_all.sum())
    for r, k in enumerate(bank.keys):
        alone = SpringBank(dim)
        alone.add_pattern(k, pats[k], eps=0.5 * len(pats[k]), penalty=0.1)
        alone.run(stream[born[k] :], ts=range(born[k], len(stream)))
        for got, want in zip(bank.column(k), alone.column(k)):
            np.testing.assert_allclose(got, want, rtol=1e-9)
        m = int(m_all[r])
        np.testing.assert_allclose(d_all[r, :m], bank.column(k)[0])
        assert np.all(np.isinf(d_all[r, m:]))
        np.testing.assert_allclose(np.sort(dd[slot == r]), np.sort(bank.column(k)[0]))
        assert sorted(pos[slot == r].tolist()) == list(range(m))
    keys, dmin, ts = bank.pending_arrays()
    assert keys == [k for k, p in zip(bank.keys, bank.pending_mask()) if p]
    for k, dm, t0 in zip(keys, dmin, ts):
        mt = bank.pending(k)
        assert (mt.distance, mt.t_start) == (dm, t0)


def _bank_state(bank: SpringBank) -> dict:
    """Everything a later tick reads: the cells in use, the slots, the layout counts."""
    n, p = bank._n, len(bank._keys)
    out = {name: getattr(bank, name)[:n].copy() for name in ("_y", *SpringBank._CELL)}
    out.update({name: getattr(bank, name)[:p].copy() for name in SpringBank._SLOT})
    out.update(
        keys=list(bank._keys), slot=dict(bank._slot), counts=(n, bank._n_dead, bank._vn, bank._vdead, bank._vcap)
    )
    return out


@pytest.mark.parametrize("penalty", [0.0, 0.05])
def test_bulk_add_remove_and_catch_up_equal_the_one_by_one_calls(penalty):
    """add_patterns, remove_patterns and add_caught_up leave the bank exactly
    (every array, bit for bit, and the layout counts that decide compaction)
    as add_pattern, remove_pattern and a caught-up scratch bank adopted do,
    and report the same matches, through regrowth and compaction."""
    rng = np.random.default_rng(21)
    dim = 5
    stream = np.cumsum(rng.normal(scale=0.3, size=(160, dim)), axis=0)
    one, bulk = SpringBank(dim, capacity=2, cells=40), SpringBank(dim, capacity=2, cells=40)
    key, compactions = 0, 0
    for t, x in enumerate(stream):
        if t >= 3 and rng.random() < 0.5:  # a catch-up of 1-4 patterns joining 0-3 frames back
            q = int(rng.integers(1, 5))
            m = rng.integers(1, 30, size=q)
            ys = [stream[int(rng.integers(0, t))] + rng.normal(scale=0.2, size=(int(k), dim)) for k in m]
            eps = 0.4 * m
            pen = np.full(q, penalty)
            joins = np.sort(rng.integers(0, 4, size=q))  # frames back from t: 3 = t-3 .. t-1 replayed
            starts = t - 3 + joins
            keys = list(range(key, key + q))
            key += q
            tmp = SpringBank(dim, capacity=q, cells=int(m.sum()))
            want = []
            for j in range(q):
                tmp.add_pattern(keys[j], ys[j], eps=eps[j], penalty=penalty)
                a, b = int(starts[j]), int(starts[j + 1]) if j + 1 < q else t
                if b > a:
                    want += tmp.run(stream[a:b], ts=range(a, b))
            vd = one._vdead
            one.adopt(tmp)
            compactions += one._vdead < vd
            got = bulk.add_caught_up(keys, np.concatenate(ys), m, eps, pen, stream[t - 3 : t], range(t - 3, t), joins)
            assert got == want
        elif rng.random() < 0.3:
            q = int(rng.integers(1, 4))
            m = rng.integers(1, 25, size=q)
            ys = [rng.normal(size=(int(k), dim)) for k in m]
            for j in range(q):
                one.add_pattern(key + j, ys[j], eps=0.5 * m[j], penalty=penalty)
            bulk.add_patterns(range(key, key + q), np.concatenate(ys), m, 0.5 * m, np.full(q, penalty))
            key += q
        if len(one) > 4 and rng.random() < 0.5:
            gone = [one.keys[int(i)] for i in rng.choice(len(one), size=int(rng.integers(1, 4)), replace=False)]
            for k in gone:
                one.remove_pattern(k)
            bulk.remove_patterns(gone)
        assert one.step(x, t) == bulk.step(x, t)
        a, b = _bank_state(one), _bank_state(bulk)
        assert a.keys() == b.keys()
        for name in a:
            if isinstance(a[name], np.ndarray):
                np.testing.assert_array_equal(a[name], b[name], err_msg=f"{name} at tick {t}")
            else:
                assert a[name] == b[name], f"{name} at tick {t}"
    assert key > 100 and compactions >= 1
    d, s, slot, pos = bulk.path_cells()
    dd, ss, _, slot2, pos2 = bulk.cell_state()
    fin = np.isfinite(dd)
    for got, want in zip((d, s, slot, pos), (dd[fin], ss[fin], slot2[fin], pos2[fin])):
        np.testing.assert_array_equal(got, want)
    # path_scores: those of them at least half their pattern in, over cells covered and a per-slot divisor
    div = 0.5 + 0.01 * np.arange(len(bulk))
    sc, st = bulk.path_scores(0.5, div)
    ok = pos + 1 >= 0.5 * bulk.lengths()[slot]
    assert ok.any() and not ok.all()
    np.testing.assert_array_equal(sc, d[ok] / ((pos[ok] + 1) * div[slot[ok]]))
    np.testing.assert_array_equal(st, s[ok])


def test_bulk_calls_refuse_bad_input():
    bank = SpringBank(2)
    bank.add_pattern("a", np.zeros((3, 2)), eps=1.0)
    with pytest.raises(SpringError, match="already in the bank"):
        bank.add_patterns(["b", "a"], np.zeros((4, 2)), [2, 2], [1.0, 1.0])
    with pytest.raises(SpringError, match="expected cells of shape"):
        bank.add_patterns(["b"], np.zeros((4, 2)), [3], [1.0])
    with pytest.raises(SpringError, match="NaN or inf"):
        bank.add_patterns(["b"], np.full((2, 2), np.nan), [2], [1.0])
    with pytest.raises(SpringError, match="no pattern 'z'"):
        bank.remove_patterns(["z"])
    bank.step(np.zeros(2), 5)
    with pytest.raises(SpringError, match="end by the bank's last tick"):
        bank.add_caught_up(["b"], np.zeros((2, 2)), [2], [1.0], None, np.zeros((2, 2)), [5, 6], [0])
    with pytest.raises(SpringError, match="ascending joins"):
        bank.add_caught_up(["b", "c"], np.zeros((4, 2)), [2, 2], [1.0, 1.0], None, np.zeros((2, 2)), [4, 5], [1, 0])
    assert bank.keys == ["a"]
