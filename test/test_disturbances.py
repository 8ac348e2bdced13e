"""Bounded disturbances: the bound at every instant, components, determinism, distribution."""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy import stats

from sim_plant.disturbances import (
    COMPONENTS,
    PROFILES,
    GustDisturbance,
    RandomDisturbance,
    SinusoidDisturbance,
    make_disturbance,
)

SEEDED_PROFILES = ("constant", "random", "sinusoid", "gust")
finite = st.floats(-1e3, 1e3, allow_nan=False, allow_infinity=False)


def _all_options(profile: str) -> dict[str, object]:
    """Profile options that exercise the non-default branches."""
    if profile == "sinusoid":
        return {"frequency_hz": 1.7, "phase_rad": 0.3, "rotating": True}
    if profile == "gust":
        return {"gust_duration_s": 0.4, "mean_gap_s": 0.3}
    return {}


@settings(derandomize=True, max_examples=300, deadline=None)
@given(
    profile=st.sampled_from(PROFILES),
    components=st.sampled_from(sorted(COMPONENTS)),
    bound=st.floats(0.0, 1e4, allow_nan=False),
    seed=st.integers(0, 2**32 - 1),
    period_s=st.floats(1e-3, 10.0),
    times_s=st.lists(st.floats(-10.0, 1e3, allow_nan=False), min_size=1, max_size=20),
    position_m=st.tuples(finite, finite, finite),
    target_m=st.none() | st.tuples(finite, finite, finite),
    rich=st.booleans(),
)
def test_bound_holds_at_every_instant(
    profile: str,
    components: str,
    bound: float,
    seed: int,
    period_s: float,
    times_s: list[float],
    position_m: tuple[float, float, float],
    target_m: tuple[float, float, float] | None,
    rich: bool,
) -> None:
    options = _all_options(profile) if rich else {}
    w_fn = make_disturbance(profile, bound, components, seed, period_s, **options)
    x = np.zeros(12)
    x[0:3] = position_m
    active = np.zeros(12, dtype=bool)
    active[COMPONENTS[components]] = True
    for t in times_s:
        w = w_fn(t, x, None if target_m is None else np.array(target_m))
        assert w.shape == (12,)
        assert np.all(np.isfinite(w))
        assert np.linalg.norm(w) <= bound * (1 + 1e-12)
        assert np.all(w[~active] == 0.0)


@pytest.mark.parametrize("profile", ["constant", "random", "sinusoid", "gust"])
def test_translational_acts_on_velocity_derivatives_only(profile: str) -> None:
    w_fn = make_disturbance(profile, 2.0, "translational", 7, 0.2, gust_duration_s=0.5, mean_gap_s=0.1)
    ws = np.array([w_fn(t) for t in np.linspace(0.0, 20.0, 2001)])
    assert np.all(ws[:, [0, 1, 2, 6, 7, 8, 9, 10, 11]] == 0.0)
    assert np.all(np.any(ws[:, 3:6] != 0.0, axis=0))  # every velocity derivative is exercised


@pytest.mark.parametrize("profile", ["constant", "random", "sinusoid", "gust"])
def test_all_components_are_exercised(profile: str) -> None:
    w_fn = make_disturbance(profile, 2.0, "all", 7, 0.2, gust_duration_s=0.5, mean_gap_s=0.1)
    ws = np.array([w_fn(t) for t in np.linspace(0.0, 20.0, 2001)])
    assert np.all(np.any(ws != 0.0, axis=0))


def test_constant_has_magnitude_w_along_the_given_direction() -> None:
    w_fn = make_disturbance("constant", 3.0, "translational", direction=[0.0, 0.0, -2.0])
    np.testing.assert_allclose(w_fn(12.3)[3:6], [0.0, 0.0, -3.0])
    w_rand = make_disturbance("constant", 3.0, "all", seed=5)
    assert np.linalg.norm(w_rand(0.0)) == pytest.approx(3.0, rel=1e-14)
    np.testing.assert_array_equal(w_rand(0.0), w_rand(99.0))


@pytest.mark.parametrize("profile", SEEDED_PROFILES)
@pytest.mark.parametrize("components", sorted(COMPONENTS))
def test_same_seed_same_values_in_any_order(profile: str, components: str) -> None:
    times = np.linspace(0.0, 30.0, 301)
    a = make_disturbance(profile, 1.5, components, 11, 0.25)
    b = make_disturbance(profile, 1.5, components, 11, 0.25)
    forward = np.array([a(t) for t in times])
    backward = np.array([b(t) for t in times[::-1]])[::-1]
    np.testing.assert_array_equal(forward, backward)
    again = np.array([a(t) for t in times])
    np.testing.assert_array_equal(forward, again)


@pytest.mark.parametrize("profile", SEEDED_PROFILES)
def test_different_seeds_differ(profile: str) -> None:
    times = np.linspace(0.0, 30.0, 301)
    a = np.array([make_disturbance(profile, 1.0, "all", 1, 0.25)(t) for t in times])
    b = np.array([make_disturbance(profile, 1.0, "all", 2, 0.25)(t) for t in times])
    assert not np.array_equal(a, b)


def test_random_is_piecewise_constant_on_resampling_intervals() -> None:
    w_fn = RandomDisturbance(1.0, "translational", seed=3, resample_period_s=0.5)
    for k in range(20):
        inside = [w_fn(k * 0.5 + s) for s in (0.0, 0.1, 0.25, 0.4999)]
        for w in inside[1:]:
            np.testing.assert_array_equal(w, inside[0])
        assert not np.array_equal(w_fn(k * 0.5 + 0.25), w_fn((k + 1) * 0.5 + 0.25))
    # Far ahead first, then back: the cache is extended in order, not by the query.
    fresh = RandomDisturbance(1.0, "translational", seed=3, resample_period_s=0.5)
    late = fresh(5000.2)
    np.testing.assert_array_equal(fresh(3.2), w_fn(3.2))
    np.testing.assert_array_equal(late, w_fn(5000.2))


@pytest.mark.parametrize("components", sorted(COMPONENTS))
def test_random_magnitude_uniform_and_direction_isotropic(components: str) -> None:
    bound, period = 2.5, 0.1
    w_fn = RandomDisturbance(bound, components, seed=2024, resample_period_s=period)
    idx = COMPONENTS[components]
    ws = np.array([w_fn((k + 0.5) * period)[idx] for k in range(6000)])
    mags = np.linalg.norm(ws, axis=1)
    assert mags.max() <= bound
    assert mags.min() < 0.01 * bound and mags.max() > 0.99 * bound  # covers [0, W]
    assert stats.kstest(mags / bound, "uniform").pvalue > 1e-3
    dirs = ws / mags[:, None]
    assert np.linalg.norm(dirs.mean(axis=0)) < 0.05  # no preferred direction
    # Isotropy: the second moment of a uniform unit vector is I / n.
    second = dirs.T @ dirs / len(dirs)
    np.testing.assert_allclose(second, np.eye(idx.size) / idx.size, atol=0.03)


def test_sinusoid_oscillates_along_direction_and_rotating_keeps_magnitude() -> None:
    d = [1.0, 0.0, 0.0]
    osc = SinusoidDisturbance(2.0, "translational", frequency_hz=0.25, phase_rad=0.0, direction=d)
    np.testing.assert_allclose(osc(1.0)[3:6], [2.0, 0.0, 0.0], atol=1e-15)  # sin(pi/2)
    np.testing.assert_allclose(osc(2.0)[3:6], [0.0, 0.0, 0.0], atol=1e-15)
    np.testing.assert_allclose(osc(3.0)[3:6], [-2.0, 0.0, 0.0], atol=1e-15)
    rot = SinusoidDisturbance(2.0, "all", seed=4, frequency_hz=0.3, rotating=True)
    ws = np.array([rot(t) for t in np.linspace(0.0, 10.0, 101)])
    np.testing.assert_allclose(np.linalg.norm(ws, axis=1), 2.0, rtol=1e-12)
    assert abs(rot.direction @ rot.orthogonal) < 1e-12
    np.testing.assert_allclose(rot(0.0), 2.0 * rot.direction, atol=1e-15)


def test_gusts_are_one_cosine_pulses_of_peak_w_and_zero_between() -> None:
    duration = 0.8
    gust = GustDisturbance(3.0, "translational", seed=9, gust_duration_s=duration, mean_gap_s=1.0)
    starts = gust.gust_starts(60.0)
    first = starts[starts < 60.0]
    assert len(first) > 10
    assert np.all(np.diff(starts) >= duration)  # non-overlapping
    for start, next_start in zip(first[:10], starts[1:11]):
        assert np.linalg.norm(gust(start + duration / 2)) == pytest.approx(3.0, rel=1e-12)
        assert np.linalg.norm(gust(start + duration / 4)) == pytest.approx(1.5, rel=1e-12)
        between = 0.5 * (start + duration + next_start)
        assert np.all(gust(between) == 0.0)
    assert np.linalg.norm(gust(first[0] - 1e-9)) == 0.0
    assert np.all(gust(-5.0) == 0.0)


def test_adversarial_opposes_the_way_to_the_target() -> None:
    for components in sorted(COMPONENTS):
        adv = make_disturbance("adversarial", 4.0, components)
        x = np.zeros(12)
        x[0:3] = [1.0, 2.0, 3.0]
        w = adv(0.0, x, np.array([4.0, 6.0, 3.0]))  # target 5 m away along (3, 4, 0)
        np.testing.assert_allclose(w[3:6], [-2.4, -3.2, 0.0])
        assert np.count_nonzero(w) == 2
        assert np.all(adv(0.0, x, None) == 0.0)
        assert np.all(adv(0.0, x, x[0:3]) == 0.0)


def test_zero_bound_is_silent() -> None:
    for profile in PROFILES:
        w_fn = make_disturbance(profile, 0.0, "all", 1, 0.5)
        assert np.all(w_fn(1.0, np.zeros(12), np.ones(3)) == 0.0)


@pytest.mark.parametrize(
    ("args", "kw", "match"),
    [
        (("breeze", 1.0), {}, "unknown disturbance profile"),
        (("random", 1.0, "rotational"), {}, "unknown disturbance components"),
        (("random", -1.0), {}, "finite and >= 0"),
        (("random", math.nan), {}, "finite and >= 0"),
        (("random", math.inf), {}, "finite and >= 0"),
        (("random", "strong"), {}, "must be a number"),
        (("random", 1.0, "all", 0, 0.0), {}, "resample_period_s"),
        (("random", 1.0, "all", 0, math.nan), {}, "resample_period_s"),
        (("sinusoid", 1.0), {"frequncy_hz": 2.0}, "unknown disturbance options"),
        (("sinusoid", 1.0), {"frequency_hz": -2.0}, "frequency_hz"),
        (("constant", 1.0, "translational"), {"direction": [1.0, 0.0]}, "direction must be 3"),
        (("constant", 1.0, "translational"), {"direction": [0.0, 0.0, 0.0]}, "non-zero"),
        (("gust", 1.0), {"gust_duration_s": 0.0}, "gust_duration_s"),
    ],
)
def test_factory_rejects_bad_arguments(args: tuple, kw: dict, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        make_disturbance(*args, **kw)


def test_factory_ignores_options_of_other_profiles() -> None:
    w_fn = make_disturbance("random", 1.0, "all", 0, 0.5, frequency_hz=3.0, gust_duration_s=1.0)
    assert isinstance(w_fn, RandomDisturbance)


def test_non_finite_time_is_rejected() -> None:
    with pytest.raises(ValueError, match="time must be finite"):
        make_disturbance("random", 1.0)(math.nan)
