"""tiny-er: reservoir sampling keeps a uniform subset of the stream; replay draws uniformly."""

from __future__ import annotations

import numpy as np

from continual.base import ContinualConfig
from continual.reservoir import ReservoirBuffer, TinyER
from training.sample_records import SAMPLE_DTYPE

CHI2_999 = {9: 27.877, 19: 43.820}  # upper-tail critical values at p = 0.001


def stream(n: int) -> np.ndarray:
    s = np.zeros(n, dtype=SAMPLE_DTYPE)
    s["anchor"] = np.arange(n)
    return s


def test_first_items_fill_the_buffer_in_order() -> None:
    buf = ReservoirBuffer(5, seed=0)
    buf.add(stream(3))
    assert len(buf) == 3 and buf.seen == 3
    assert buf.stored()["anchor"].tolist() == [0, 1, 2]


def test_every_item_is_kept_with_probability_m_over_n() -> None:
    n, m, trials = 20, 5, 4000
    counts = np.zeros(n)
    for t in range(trials):
        buf = ReservoirBuffer(m, seed=t)
        buf.add(stream(n))
        kept = buf.stored()["anchor"]
        assert len(kept) == m and len(set(kept.tolist())) == m
        counts[kept] += 1
    expected = trials * m / n  # 1000 per item
    chi2 = float(((counts - expected) ** 2 / expected).sum())
    # inclusion counts of a fixed-size sample are negatively correlated, so this statistic is
    # stochastically smaller than chi2(19): the test is conservative, never anti-conservative
    assert chi2 < CHI2_999[19], (chi2, counts)
    # and a biased "keep the latest" or "keep the first" buffer would fail it badly
    assert counts[:5].mean() < 1.1 * expected and counts[-5:].mean() < 1.1 * expected


def test_replay_draws_are_uniform_and_without_replacement() -> None:
    buf = ReservoirBuffer(10, seed=1)
    buf.add(stream(10))
    rng = np.random.default_rng(2)
    counts = np.zeros(10)
    for _ in range(3000):
        pick = buf.sample(4, rng)["anchor"]
        assert len(set(pick.tolist())) == 4
        counts[pick] += 1
    expected = 3000 * 4 / 10
    assert float(((counts - expected) ** 2 / expected).sum()) < CHI2_999[9]


def test_state_round_trip_continues_identically() -> None:
    a = ReservoirBuffer(4, seed=3)
    a.add(stream(9))
    b = ReservoirBuffer(1, seed=99)
    b.load_state_dict(a.state_dict())
    more = stream(30)
    a.add(more)
    b.add(more)
    np.testing.assert_array_equal(a.stored(), b.stored())
    np.testing.assert_array_equal(a.sample(3), b.sample(3))


def test_tiny_er_inserts_only_during_the_first_epoch() -> None:
    from types import SimpleNamespace

    er = TinyER(ContinualConfig(memory_size=8, clusters=2), seed=0)
    assert er.replay_draw(4, None) is None  # type: ignore[arg-type]
    er.after_optimizer_step(SimpleNamespace(current=stream(6), first_epoch=True), None)  # type: ignore[arg-type]
    er.after_optimizer_step(SimpleNamespace(current=stream(6), first_epoch=False), None)  # type: ignore[arg-type]
    assert er.buffer.seen == 6
    got = er.replay_draw(4, None)  # type: ignore[arg-type]
    assert got is not None and len(got) == 4


def test_a_buffer_of_one_item_survives_a_checkpoint(tmp_path) -> None:  # type: ignore[no-untyped-def]
    """One stored record: NumPy calls its field views contiguous with the record's stride, which torch refused."""
    import torch

    buf = ReservoirBuffer(1, seed=0)
    buf.add(stream(7))
    torch.save(buf.state_dict(), tmp_path / "ck.pt")
    back = ReservoirBuffer(1, seed=0)
    back.load_state_dict(torch.load(tmp_path / "ck.pt", weights_only=True))
    assert back.stored().tolist() == buf.stored().tolist() and len(back) == 1 and back.seen == 7
