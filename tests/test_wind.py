"""Wind models: constant and sinusoidal exactly; Dryden's statistics at two time steps; determinism."""

from __future__ import annotations

import math

import numpy as np
import pytest

from offboard.kernel import mission as mission_mod
from sim_bridge import scenario
from sim_bridge import wind as wind_mod
from sim_bridge.wind import (
    ConstantWind,
    DrydenWind,
    SinusoidalWind,
    WindError,
    dryden_gusts,
    dryden_scales,
)

M, m, G = 1.1, 0.4, 9.81


def integral_scale_m(x: np.ndarray, dt: float, airspeed: float, max_lag_s: float) -> float:
    """The integral of the sample's normalised autocorrelation up to max_lag_s, times the airspeed (m)."""
    x = x - x.mean()
    n = len(x)
    spectrum = np.fft.rfft(x, 2 * n)
    acf = np.fft.irfft(spectrum * np.conj(spectrum), 2 * n)[:n] / np.arange(n, 0, -1)
    acf /= acf[0]
    lags = int(round(max_lag_s / dt))
    return float(np.trapezoid(acf[: lags + 1], dx=dt)) * airspeed


def test_constant_wind_is_the_missions_forces_at_every_time() -> None:
    mission = mission_mod.load(None, ["wind.load_force_n=[0.3, -0.1, 0.2]", "wind.vehicle_force_n=[1, 2, 3]"])
    wind = scenario.wind(mission)
    assert isinstance(wind, ConstantWind)
    for t in np.random.default_rng(0).uniform(0, 1000, 50):
        w, W = wind.forces(float(t))
        np.testing.assert_array_equal(w, [0.3, -0.1, 0.2])
        np.testing.assert_array_equal(W, [1.0, 2.0, 3.0])


def test_sinusoidal_wind_is_the_papers_simulation_5() -> None:
    """W = 0.1 M g s/|s|, s = (2 + 0.1 cos t, 2 + 0.1 sin t, 1); w = 0.1 m g s/|s|, s = (1 + 0.1 cos t,
    0.1 sin t, -1): the paper's mission file through from_mission."""
    wind = scenario.wind(mission_mod.load(mission_mod.resources.files("offboard.missions.paper")
                                                  .joinpath("time_varying_wind.toml")))
    assert isinstance(wind, SinusoidalWind)
    for t in np.random.default_rng(1).uniform(0, 200, 200):
        s_W = np.array([2 + 0.1 * math.cos(t), 2 + 0.1 * math.sin(t), 1.0])
        s_w = np.array([1 + 0.1 * math.cos(t), 0.1 * math.sin(t), -1.0])
        w, W = wind.forces(float(t))
        np.testing.assert_allclose(W, 0.1 * M * G * s_W / np.linalg.norm(s_W), rtol=1e-6)
        np.testing.assert_allclose(w, 0.1 * m * G * s_w / np.linalg.norm(s_w), rtol=1e-6)


def test_sinusoidal_wind_keeps_each_magnitude() -> None:
    rng = np.random.default_rng(2)
    for _ in range(20):
        wind = SinusoidalWind(float(rng.uniform(0.1, 2)), float(rng.uniform(0.1, 2)),
                              tuple(rng.normal(size=3)), tuple(rng.normal(size=3)),  # type: ignore[arg-type]
                              float(rng.uniform(0, 0.5)), float(rng.uniform(0.2, 3)))
        for t in rng.uniform(0, 100, 10):
            w, W = wind.forces(float(t))
            assert np.linalg.norm(w) == pytest.approx(wind.load_magnitude_n, rel=1e-12)
            assert np.linalg.norm(W) == pytest.approx(wind.vehicle_magnitude_n, rel=1e-12)


def test_sinusoidal_direction_through_zero_is_refused() -> None:
    with pytest.raises(WindError, match="passes through zero"):
        SinusoidalWind(1.0, 1.0, (0.1, 0.0, 0.0), (1.0, 0.0, 0.0), 0.1, 1.0)


def test_dryden_scales_follow_mil_f_8785c_in_feet() -> None:
    # At 1000 ft the low-altitude form gives L_u = L_v = L_w = 1000 ft and sigma_u = sigma_v = sigma_w.
    top = dryden_scales(10.0, 1000 * 0.3048)
    np.testing.assert_allclose(top.sigma_m_s, [1.0, 1.0, 1.0], rtol=1e-12)
    np.testing.assert_allclose(top.length_m, [304.8, 304.8, 304.8], rtol=1e-12)
    # At 100 ft: 0.177 + 0.0823 = 0.2593; L_w = 100 ft = 30.48 m, L_u = 100 ft / 0.2593^1.2.
    low = dryden_scales(4.0, 30.48)
    assert low.length_m[2] == pytest.approx(30.48)
    assert low.length_m[0] == pytest.approx(30.48 / 0.2593**1.2, rel=1e-12) == low.length_m[1]
    assert low.sigma_m_s[2] == pytest.approx(0.4)
    assert low.sigma_m_s[0] == pytest.approx(0.4 / 0.2593**0.4, rel=1e-12)
    assert low.integral_scale_m == (low.length_m[0], low.length_m[1] / 2, low.length_m[2] / 2)
    # Below 10 ft the model is clamped.
    assert dryden_scales(4.0, 1.0).length_m[2] == pytest.approx(3.048)


@pytest.mark.parametrize("dt_s", [0.5, 1.5, 7.5])
def test_dryden_statistics_do_not_depend_on_the_step(dt_s: float) -> None:
    """2^18 samples (>= 1e5) at each of three steps, the last half the time scale T = L/V of about 15 s
    (where an Euler discretisation's sigma is 15 % off): each component's standard deviation within 10 % of sigma
    and its integral scale (autocorrelation integrated to 6 L/V, times the airspeed) within 20 % of the
    model's (L for u, L/2 for v and w: see DrydenScales.integral_scale_m)."""
    airspeed = 20.0
    scales = dryden_scales(8.0, 300.0)
    gusts = dryden_gusts(scales, airspeed, dt_s, 2**18, np.random.default_rng(11))
    for i in range(3):
        assert gusts[:, i].std() == pytest.approx(scales.sigma_m_s[i], rel=0.10)
        measured = integral_scale_m(gusts[:, i], dt_s, airspeed, 6 * scales.length_m[i] / airspeed)
        assert measured == pytest.approx(scales.integral_scale_m[i], rel=0.20)


def test_dryden_lag_one_correlation_is_exact_at_any_step() -> None:
    """u is a sampled Ornstein-Uhlenbeck process: corr(u_k, u_k+1) = exp(-dt V / L_u) exactly, also for a
    step longer than the time scale (an Euler discretisation gets this wrong)."""
    scales = dryden_scales(5.0, 50.0)
    airspeed = 10.0
    T = scales.length_m[0] / airspeed
    for dt in (0.05 * T, 2.0 * T):
        u = dryden_gusts(scales, airspeed, dt, 200_000, np.random.default_rng(3))[:, 0]
        assert np.corrcoef(u[:-1], u[1:])[0, 1] == pytest.approx(math.exp(-dt / T), abs=0.01)


DRYDEN_MEAN_W, DRYDEN_MEAN_VEHICLE = np.array([0.1, 0.0, -0.05]), np.array([0.6, 0.8, 0.2])


def make_dryden(seed: int, grid_dt_s: float | None = None) -> DrydenWind:
    return DrydenWind(DRYDEN_MEAN_W, DRYDEN_MEAN_VEHICLE, dryden_scales(5.0, 10.0), 5.0, 0.1, 0.3, seed,
                      grid_dt_s=grid_dt_s)


def test_dryden_wind_is_deterministic_in_t_whatever_the_order_of_the_questions() -> None:
    times = np.random.default_rng(4).uniform(0, 120, 300)
    first, second = make_dryden(7), make_dryden(7)
    forward = [first.forces(float(t)) for t in sorted(times)]
    jumbled = {float(t): second.forces(float(t)) for t in times}
    for t, (w, W) in zip(sorted(times), forward):
        np.testing.assert_array_equal(w, jumbled[float(t)][0])
        np.testing.assert_array_equal(W, jumbled[float(t)][1])
    other = make_dryden(8)
    assert not np.allclose(other.forces(50.0)[1], first.forces(50.0)[1])


def test_dryden_forces_are_the_mean_plus_drag_times_the_exact_gusts_interpolated() -> None:
    wind = make_dryden(5, grid_dt_s=0.02)
    dt = wind.grid_dt_s
    count = 3 * wind_mod.BLOCK_SAMPLES  # across block boundaries
    reference = dryden_gusts(wind.scales, 5.0, dt, count + 1, np.random.default_rng(5))
    # the u axis is the mean vehicle force's horizontal direction (0.6, 0.8), v to its left, w up
    axes = np.array([[0.6, 0.8, 0.0], [-0.8, 0.6, 0.0], [0.0, 0.0, 1.0]])
    gust_enu = reference @ axes
    mean_w, mean_W = DRYDEN_MEAN_W, DRYDEN_MEAN_VEHICLE
    for k in (0, 1, 17, wind_mod.BLOCK_SAMPLES - 1, wind_mod.BLOCK_SAMPLES, count - 1):
        w, W = wind.forces(k * dt)
        np.testing.assert_allclose(W, mean_W + 0.3 * gust_enu[k], atol=1e-12)
        np.testing.assert_allclose(w, mean_w + 0.1 * gust_enu[k], atol=1e-12)
        np.testing.assert_allclose(wind.gust_m_s(k * dt), gust_enu[k], atol=1e-12)
        _, W_mid = wind.forces((k + 0.25) * dt)
        np.testing.assert_allclose(W_mid, mean_W + 0.3 * (0.75 * gust_enu[k] + 0.25 * gust_enu[k + 1]), atol=1e-12)


def test_dryden_forces_have_the_models_spread_over_a_long_flight() -> None:
    wind = make_dryden(9, grid_dt_s=0.05)
    samples = np.array([wind.forces(k * 0.05)[1] for k in range(100_000)])  # 5000 s, the vehicle's force
    gust = (samples - DRYDEN_MEAN_VEHICLE) / 0.3
    horizontal = np.sqrt(0.5 * (gust[:, 0].var() + gust[:, 1].var()))
    assert horizontal == pytest.approx(wind.scales.sigma_m_s[0], rel=0.10)
    assert gust[:, 2].std() == pytest.approx(wind.scales.sigma_m_s[2], rel=0.10)


def test_dryden_refuses_negative_and_forgotten_times() -> None:
    wind = make_dryden(1, grid_dt_s=0.01)
    with pytest.raises(WindError):
        wind.forces(-0.1)
    block_s = wind_mod.BLOCK_SAMPLES * 0.01
    wind.forces((wind_mod.RETAINED_BLOCKS + 2) * block_s)
    with pytest.raises(WindError, match="older"):
        wind.forces(0.5)


def test_from_mission_builds_the_dryden_model_from_its_keys() -> None:
    mission = mission_mod.load(None, ["wind.model=dryden", "wind.dryden.wind_speed_m_s=6.0",
                                      "wind.dryden.altitude_m=20.0", "wind.dryden.airspeed_m_s=4.0",
                                      "wind.seed=3"])
    wind = scenario.wind(mission)
    assert isinstance(wind, DrydenWind)
    assert wind.scales == dryden_scales(6.0, 20.0) and wind.airspeed_m_s == 4.0
    assert wind.drag_n_s_m == (mission.wind.dryden.load_drag_n_s_m, mission.wind.dryden.vehicle_drag_n_s_m)
    same = scenario.wind(mission)
    np.testing.assert_array_equal(wind.forces(12.345)[0], same.forces(12.345)[0])
