"""The backstepping law of Section VII: for every step k, W_k written from the paper's formulas equals
dV_k/dt computed independently (AD gradient of V_k times the closed-loop field built from the canonical
field (13)), and W_k <= 0, on seeded random states of the domain, for several gain sets; a negative test
with the printed sign of (73c); the law's canonical pieces against offboard.canonical; and the complete law
u_cl of (82) against the physical plant (4) of offboard.model."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import casadi as ca
import numpy as np
import pytest

from offboard.control import canonical
from offboard.kernel import mission
from offboard.kernel import trajectory
from offboard.control import law
from offboard.control.controller import Controller, Gains
from offboard.kernel.model import Params, disturbances, dynamics

BASE = dict(mission.PAPER_GAINS)
GAIN_SETS = {
    "paper": BASE,
    "gamma_theta_50": {**BASE, "gamma_theta": 50.0},
    "vbar_inf": {**BASE, "V_bar_1": np.inf, "V_bar_2": np.inf, "k_dT": 30.0},
    "mixed": {**BASE, "kp": 0.3, "sigma_p": 2.0, "kd": 1.0, "sigma_d": 1.0, "beta": 0.4, "k_theta": 1.0,
              "gamma_theta": 0.5, "k_omega": 2.0, "gamma_omega": 3.0, "k_dT": 0.5, "k_DT": 10.0,
              "k_dtau": 1.0, "k_Dtau": 20.0, "proj_delta": 0.5, "V_bar_1": 0.3, "V_bar_2": 40.0},
}
PHYSICAL = Params(1.1, 0.4, 1.1)


def gains(name: str, physical: Params = PHYSICAL) -> Gains:
    return Gains(**GAIN_SETS[name], M=physical.M, m=physical.m, l=physical.l)


def unit(rng: np.random.Generator) -> np.ndarray:
    x = rng.normal(size=3)
    return x / np.linalg.norm(x)


def in_ball(rng: np.random.Generator, radius: float) -> np.ndarray:
    return radius * rng.uniform() ** (1 / 3) * unit(rng)


def random_x6(rng: np.random.Generator, g: Gains) -> dict[str, np.ndarray]:
    """A random x6 of (81) in the domain: n unit, omega tangent, ||g0|| > u_bar + d_hat_bound, estimates in
    their balls, errors of all scales."""
    n = unit(rng)
    lo = g.u_bar + g.d_hat_bound
    return {"e": rng.normal(size=3) * rng.choice([0.01, 0.3, 3.0, 30.0]),
            "nu": rng.normal(size=3) * rng.choice([0.01, 0.3, 3.0]),
            "g0": unit(rng) * rng.uniform(lo + 0.05, 15.0), "n": n,
            "g1": rng.normal(size=3) * rng.choice([0.1, 3.0]),
            "d_T": in_ball(rng, g.d_hat_bound), "D_T": in_ball(rng, g.D_hat_bound),
            "omega": np.cross(n, rng.normal(size=3) * rng.choice([0.1, 1.0, 5.0])),
            "g2": rng.normal(size=3) * rng.choice([0.1, 3.0]),
            "d_tau": in_ball(rng, g.d_hat_bound), "D_tau": in_ball(rng, g.D_hat_bound)}


def derivative_check(k: int, printed_73c: bool = False) -> ca.Function:
    """(dV_k/dt along the step's closed-loop field, W_k) as a Function of (x6 blocks, d, D, g3, prm)."""
    s = law.build(printed_73c)
    dv = ca.jtimes(s.V[k], s.state(k), s.field[k])
    return ca.Function(f"check{k}", [s.x[b] for b in law.X6_BLOCKS] + [s.d, s.D, s.g3, s.prm], [dv, s.W[k]])


@pytest.mark.parametrize("gain_set", list(GAIN_SETS))
@pytest.mark.parametrize("k", [1, 2, 3, 4, 5, 6])
def test_w_k_is_dv_k_dt_and_non_positive(k: int, gain_set: str) -> None:
    g = gains(gain_set)
    check, prm = derivative_check(k), g.vector()
    rng = np.random.default_rng(100 + k)
    for _ in range(400):
        x = random_x6(rng, g)
        d, D = in_ball(rng, g.d_bound), in_ball(rng, g.D_bound)
        dv, w = (float(o) for o in check(*(x[b] for b in law.X6_BLOCKS), d, D, rng.normal(size=3), prm))
        assert dv == pytest.approx(w, rel=1e-9, abs=1e-10)
        assert w <= 1e-12


def test_printed_sign_of_73c_breaks_the_lyapunov_decrease() -> None:
    """With (73c) as printed and gamma_theta = 50 > k_theta k_omega gamma_omega, dV_6/dt > 0 where n is near
    n_cl and omega - omega_2 = -c gamma_theta S(n) n_cl / (k_omega gamma_omega): the printed sign adds
    2 <S(n) grad_n V_4, omega - omega_2> instead of cancelling it (errata 1). The corrected law keeps
    dV_6/dt <= 0 at the same states."""
    g = gains("gamma_theta_50")
    prm = g.vector()
    printed, fixed = derivative_check(6, printed_73c=True), derivative_check(6)
    s = law.build()
    omega_2 = ca.Function("omega_2", [s.x[b] for b in law.X6_BLOCKS] + [s.prm], [s.omega_2])
    rng = np.random.default_rng(7)
    positive = 0
    for _ in range(200):
        x = random_x6(rng, g)
        x["e"], x["nu"] = 0.05 * unit(rng), 0.05 * unit(rng)
        sat = lambda y, sigma: sigma * y / np.sqrt(sigma**2 + y @ y)  # noqa: E731
        t3d = -g.kp * sat(x["e"], g.sigma_p) - g.kd * sat(x["nu"], g.sigma_d) + x["g0"] - x["d_T"]
        n_cl = t3d / np.linalg.norm(t3d)
        axis = np.cross(n_cl, unit(rng))
        axis /= np.linalg.norm(axis)
        angle = rng.uniform(0.02, 0.2)
        x["n"] = np.cos(angle) * n_cl + np.sin(angle) * np.cross(axis, n_cl)
        base = np.asarray(omega_2(*(x[b] for b in law.X6_BLOCKS), prm)).ravel()
        scale = rng.uniform(0.5, 1.5) * g.gamma_theta / (g.k_omega * g.gamma_omega)
        x["omega"] = base - scale * np.cross(x["n"], n_cl)
        d, D = in_ball(rng, g.d_bound), in_ball(rng, g.D_bound)
        args = [*(x[b] for b in law.X6_BLOCKS), d, D, rng.normal(size=3), prm]
        positive += float(printed(*args)[0]) > 0
        assert float(fixed(*args)[0]) <= 1e-12
    assert positive >= 50, positive


def test_canonical_pieces_agree_with_offboard_canonical(rng: np.random.Generator) -> None:
    """phi_t (9), the input map (10) and the field (13) as the law builds them equal offboard.canonical's."""
    z, jet, prm = ca.SX.sym("z", 12), ca.SX.sym("jet", 15), ca.SX.sym("prm", len(law.PARAM_NAMES))
    T, tau, d, D = ca.SX.sym("T"), ca.SX.sym("tau", 3), ca.SX.sym("d", 3), ca.SX.sym("D", 3)
    c = law.canonical_from_physical(z, jet, prm)
    u = law.input_map(c["n"], c["omega"], T, tau, prm)
    s = law.build()
    e_dot, nu_dot = law._canonical({"nu": c["nu"], "n": c["n"], "g0": c["g0"]}, T, d, D)
    p_phi = law.SymbolicParams(prm).phi(c["n"])
    omega_dot = ca.mtimes(law.proj_perp(c["n"]), tau + ca.mtimes(p_phi, D))
    f = ca.Function("f", [z, jet, prm, T, tau, d, D],
                    [ca.vertcat(c["e"], c["nu"], c["n"], c["omega"]), c["g0"], u,
                     ca.vertcat(e_dot, nu_dot, ca.cross(c["omega"], c["n"]), omega_dot)])
    assert s is law.build()
    g = gains("paper")
    for _ in range(200):
        p = rng.normal(size=3)
        n = unit(rng)
        om = np.cross(n, rng.normal(size=3))
        zz = np.concatenate([p, p + PHYSICAL.l * n, rng.normal(size=3), np.zeros(3)])
        zz[9:12] = zz[6:9] + PHYSICAL.l * np.cross(om, n)
        jj = rng.normal(size=15)
        TT, tt, dd, DD = rng.normal(), rng.normal(size=3), rng.normal(size=3), rng.normal(size=3)
        x, g0, uu, field = (np.asarray(o).ravel() for o in f(zz, jj, g.vector(), TT, tt, dd, DD))
        np.testing.assert_allclose(x, canonical.phi(zz, jj[0:3], jj[3:6]), atol=1e-12)
        np.testing.assert_allclose(g0, canonical.gravity_jet(jj.reshape(5, 3), 9.81)[0], atol=1e-12)
        np.testing.assert_allclose(uu, canonical.input_transform(PHYSICAL, x, TT, tt), atol=1e-11)
        np.testing.assert_allclose(field, canonical.canonical_field(PHYSICAL, x, TT, tt, g0, dd, DD), atol=1e-11)


def physical_v6() -> ca.Function:
    """(V_6, W_6) at x6 = f_{6,t}(z, xi) of (81), and V_6's gradients in z, xi and the jet."""
    s = law.build()
    z, xi = ca.SX.sym("z", 12), ca.SX.sym("xi", 12)
    jet, prm = ca.SX.sym("jet", 15), ca.SX.sym("prm", len(law.PARAM_NAMES))
    c = law.canonical_from_physical(z, jet, prm)
    args = {**c, "d_T": xi[0:3], "D_T": xi[3:6], "d_tau": xi[6:9], "D_tau": xi[9:12]}
    inner = ca.Function("inner", [s.x[b] for b in law.X6_BLOCKS] + [s.d, s.D, s.g3, s.prm], [s.V[6], s.W[6]])
    d, D, g3 = ca.SX.sym("d", 3), ca.SX.sym("D", 3), ca.SX.sym("g3", 3)
    v6, w6 = inner(*(args[b] for b in law.X6_BLOCKS), d, D, g3, prm)
    grads = [ca.gradient(v6, a) for a in (z, xi, jet)]
    return ca.Function("v6", [z, xi, jet, d, D, g3, prm], [v6, w6, *grads])


@pytest.mark.parametrize("gain_set", ["paper", "gamma_theta_50", "mixed"])
def test_complete_law_on_the_physical_plant(gain_set: str, rng: np.random.Generator) -> None:
    """Closing the plant (4) of offboard.model with u_cl of (82), and the estimators with xi_dot, the time
    derivative of V_6(f_{6,t}(z, xi)) along the lead's trajectory equals W_6 (and is <= 0): this checks
    phi_t, nu_x and the composition with the physical system, not only the canonical steps."""
    g = gains(gain_set)
    cfg = mission.load("missions/paper/baseline.toml").trajectory
    traj = trajectory.from_mission(cfg)
    ctrl = Controller(g, compiled_law=False)
    v6 = physical_v6()
    w = np.array([0.2774687, 0.0, -0.2774687]) * rng.uniform(0, 1.5)
    W = np.array([0.7194, 0.7194, 0.3597]) * rng.uniform(0, 1.5)
    d, D = disturbances(PHYSICAL, w, W)
    for _ in range(100):
        t = rng.uniform(0, 12)
        jet = traj.jet(t, 5)
        n = unit(rng)
        p = jet[0] + rng.normal(size=3) * rng.choice([0.01, 1.0, 5.0])
        v = jet[1] + rng.normal(size=3)
        z = np.concatenate([p, p + PHYSICAL.l * n, v, v + PHYSICAL.l * np.cross(rng.normal(size=3), n)])
        xi = np.concatenate([in_ball(rng, g.d_hat_bound), in_ball(rng, g.D_hat_bound),
                             in_ball(rng, g.d_hat_bound), in_ball(rng, g.D_hat_bound)])
        u, xi_dot = ctrl.evaluate(z, xi, jet)
        z_dot = dynamics(PHYSICAL, z, u, w, W)
        _, w6, gz, gxi, gjet = (np.asarray(o).ravel() for o in v6(z, xi, jet[:5].ravel(), d, D, jet[5], g.vector()))
        dv6 = gz @ z_dot + gxi @ xi_dot + gjet @ jet[1:6].ravel()
        assert dv6 == pytest.approx(w6, rel=1e-8, abs=1e-9)
        assert w6 <= 1e-12


def test_estimators_off_freezes_xi(rng: np.random.Generator) -> None:
    g = dataclasses.replace(gains("paper"), estimators=False)
    ctrl = Controller(g, compiled_law=False)
    traj = trajectory.from_mission(mission.load("missions/paper/baseline.toml").trajectory)
    z = np.array([7.0, 7, 7, 7, 7, 8.1, 0, 0, 0, 0, 0, 0])
    _, xi_dot = ctrl.evaluate(z, np.zeros(12), traj.jet(0.0))
    assert np.all(xi_dot == 0.0)


def test_compiled_law_equals_interpreted(tmp_path: Path, monkeypatch: pytest.MonkeyPatch,
                                         rng: np.random.Generator) -> None:
    monkeypatch.setenv("SLUNGLOAD_CACHE_DIR", str(tmp_path))
    g = gains("mixed")
    fast, slow = Controller(g), Controller(g, compiled_law=False)
    if not fast.compiled:
        pytest.skip("no C compiler here: the interpreted fallback is the only path")
    assert list(tmp_path.glob("u_cl_*.so"))
    traj = trajectory.from_mission(mission.load("missions/paper/baseline.toml").trajectory)
    for _ in range(50):
        z = np.concatenate([rng.normal(size=3), np.zeros(3), rng.normal(size=3), np.zeros(3)])
        n = unit(rng)
        z[3:6], z[9:12] = z[0:3] + 1.1 * n, z[6:9] + np.cross(rng.normal(size=3), n)
        xi = rng.uniform(-0.5, 0.5, size=12)
        jet = traj.jet(rng.uniform(0, 12))
        for a, b in zip(fast.evaluate(z, xi, jet), slow.evaluate(z, xi, jet)):
            np.testing.assert_allclose(a, b, rtol=1e-12, atol=1e-12)


def test_gains_from_mission_use_the_controllers_belief() -> None:
    m = mission.load("missions/paper/model_mismatch.toml")
    g = Gains.from_mission(m)
    assert (g.M, g.m, g.l) == (1.1, 0.44, 1.21)
    assert (g.d_bound, g.d_hat_bound, g.D_bound, g.D_hat_bound) == (2.4, 2.7, 3.0, 3.3)
    vec = g.vector()
    assert vec[law.PARAM_NAMES.index("inv_V_bar_1")] == pytest.approx(1 / 1.5)
    base = Gains.from_mission(mission.load("missions/paper/baseline.toml"))
    assert (base.M, base.m, base.l) == (1.1, 0.4, 1.1)


def test_without_a_compiler_the_interpreted_law_is_used(monkeypatch: pytest.MonkeyPatch, tmp_path: Path,
                                                       rng: np.random.Generator) -> None:
    monkeypatch.setenv("SLUNGLOAD_CACHE_DIR", str(tmp_path))
    monkeypatch.setenv("CC", "no-such-c-compiler")
    ctrl = Controller(gains("paper"))
    assert not ctrl.compiled and not list(tmp_path.glob("*.so"))
    z = np.array([7.0, 7, 7, 7, 7, 8.1, 0, 0, 0, 0, 0, 0])
    jet = rng.normal(size=(5, 3))
    u, xi_dot = ctrl.evaluate(z, np.zeros(12), jet)
    ref = law.law_function()(z, np.zeros(12), jet.ravel(), gains("paper").vector())
    np.testing.assert_allclose(u, np.asarray(ref[0]).ravel(), rtol=1e-14)
