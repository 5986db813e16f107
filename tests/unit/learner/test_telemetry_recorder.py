"""The recorder's pure parts: the recorded-telemetry chunk codec, the downsampler's bounds and
the trial-id filter (the recorder against zenoh and Redis: tests/integration)."""

from __future__ import annotations

import numpy as np
import pytest

from services.learner.telemetry_recorder import (
    RecordedTelemetry,
    TrialDownsampler,
    decode_recorded,
    encode_recorded,
    is_experiment_trial,
)
from shared.errors import InputError
from shared.schemas.bridge import EVENT_END, EVENT_FALL, EVENT_STEP


def _frames(t0: float, n: int, *, dt: float = 0.001, events: dict[int, int] | None = None,
            seed: int = 0) -> RecordedTelemetry:
    """``n`` 1 kHz frames from ``t0`` with random states (``events``: index -> bits)."""
    rng = np.random.default_rng(seed)
    ev = np.zeros(n, np.uint8)
    for i, bits in (events or {}).items():
        ev[i] = bits
    return RecordedTelemetry(
        trial_id="exp-i0-A-a0-00ff", t_s=t0 + dt * np.arange(n), q=rng.normal(size=(n, 7)),
        v=rng.normal(size=(n, 7)), u_nm=rng.normal(size=(n, 4)), tau=rng.uniform(size=n),
        stance=rng.integers(0, 2, n).astype(np.uint8), events=ev)


def test_chunks_round_trip_in_float32() -> None:
    a, b = _frames(0.0, 7, seed=1), _frames(0.007, 5, seed=2, events={4: EVENT_END})
    rec = decode_recorded("exp-i0-A-a0-00ff", [encode_recorded(a), encode_recorded(b)])
    assert rec.n == 12 and rec.trial_id == "exp-i0-A-a0-00ff"
    for name in ("t_s", "q", "v", "u_nm", "tau"):
        want = np.concatenate([getattr(a, name), getattr(b, name)])
        np.testing.assert_allclose(getattr(rec, name), want, rtol=1e-6, atol=1e-6)
    np.testing.assert_array_equal(rec.stance, np.concatenate([a.stance, b.stance]))
    assert rec.events[-1] == EVENT_END and int(rec.events[:-1].sum()) == 0
    assert len(encode_recorded(a)) == 12 + 7 * 22 * 4  # 88 bytes a frame
    assert decode_recorded("x", []).n == 0


@pytest.mark.parametrize("chunk, field", [
    (b"GPRT", "telemetry[0]"),
    (b"XXXX" + bytes(8), "telemetry[0]"),
])
def test_a_malformed_chunk_is_refused_naming_it(chunk: bytes, field: str) -> None:
    with pytest.raises(InputError) as err:
        decode_recorded("x", [chunk])
    assert err.value.field == field


def test_a_truncated_chunk_is_refused() -> None:
    good = encode_recorded(_frames(0.0, 3))
    with pytest.raises(InputError, match="bytes for 3 frames"):
        decode_recorded("x", [good[:-4]])


def test_the_downsampler_keeps_100_hz_carries_events_and_keeps_the_end() -> None:
    sampler = TrialDownsampler(rate_hz=100.0, max_frames=10_000)
    kept = []
    # 2 s of 1 kHz frames in batches of 10, a step at frames 503 and 1207 (dropped frames),
    # the end on the last frame (also a dropped one: 1999 is not on the 10 ms grid)
    steps = {503: EVENT_STEP, 1207: EVENT_STEP, 1999: EVENT_END}
    for k in range(200):
        batch = _frames(k * 0.010, 10, events={i - 10 * k: e for i, e in steps.items()
                                              if 10 * k <= i < 10 * k + 10}, seed=k)
        part = sampler.take(batch)
        if part is not None:
            kept.append(part)
    rec = RecordedTelemetry.concatenate("t", kept)
    assert sampler.seen == 2000
    assert rec.n == 201  # 0, 10, ..., 1990 ms and the end at 1999 ms
    assert np.all(np.diff(rec.t_s[:-1]) >= 0.010 - 1e-9)
    assert rec.t_s[-1] == pytest.approx(1.999) and rec.events[-1] & EVENT_END
    marked = rec.t_s[(rec.events & EVENT_STEP) > 0]
    np.testing.assert_allclose(marked, [0.510, 1.210])  # the next kept frame after each step
    assert sampler.ended and not sampler.truncated


def test_the_downsampler_stops_at_its_cap_and_says_so() -> None:
    sampler = TrialDownsampler(rate_hz=1000.0, max_frames=25)
    parts = [sampler.take(_frames(k * 0.010, 10)) for k in range(5)]
    assert sum(p.n for p in parts if p is not None) == 25
    assert parts[-1] is None and sampler.truncated


def test_a_fall_is_kept_even_between_periods() -> None:
    sampler = TrialDownsampler(rate_hz=10.0)
    part = sampler.take(_frames(0.0, 40, events={37: EVENT_FALL}))
    assert part is not None
    np.testing.assert_allclose(part.t_s, [0.0, 0.037])
    assert part.events[-1] & EVENT_FALL


@pytest.mark.parametrize("rate_hz, max_frames, field", [(0.0, 10, "rate_hz"),
                                                        (100.0, 0, "max_frames")])
def test_bad_bounds_are_refused(rate_hz: float, max_frames: int, field: str) -> None:
    with pytest.raises(InputError) as err:
        TrialDownsampler(rate_hz=rate_hz, max_frames=max_frames)
    assert err.value.field == field


def test_only_the_experiments_own_trials_are_its() -> None:
    assert is_experiment_trial("demo", "demo-i0-A-a0-0123456789abcdef")
    assert is_experiment_trial("demo", "demo-i12-B-a2-ff")
    assert not is_experiment_trial("demo", "demo-2-i0-A-a0-0123456789abcdef")
    assert not is_experiment_trial("demo-2", "demo-i0-A-a0-0123")
    assert not is_experiment_trial("a.b", "axb-i0-A-a0-00")  # the id is matched literally
    assert not is_experiment_trial("demo", "walk-1")
