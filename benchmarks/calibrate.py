"""``oo.calibrate`` against a generic solver on the stacked problem: 8 shared parameters.

    OMP_NUM_THREADS=1 python benchmarks/calibrate.py [--windows N] [--generic-windows M]

A chain of four pendulum joints, each pulled toward its neighbours, under a saturated
joint-space PD controller, ``a_j = A_MAX tanh((kp_j (u_j - q_j) - kd_j v_j) / A_MAX)``,
Euler steps of 0.05 s, horizon 3, goals (the four joint targets) recovered from start
and end states (8 numbers per window). The 8 shared gains ``(kp_j, kd_j)`` are unknown;
every window has its own latent 4-D goal. Targets carry Gaussian noise of ``--noise``
(default 1e-3).

- ``oo.calibrate`` (variable projection: batched inverse for the goals, Levenberg-Marquardt
  on theta through the reduced Jacobian), on ``--windows`` windows (default 100,000);
- ``scipy.optimize.least_squares`` (``trf``, ``tr_solver="lsmr"``) over theta and all goals
  stacked, given the exact sparse Jacobian (the same CasADi derivatives, assembled as a
  CSR matrix with the 8 dense theta columns and one 8x4 block per window), on
  ``--generic-windows`` windows (default 10,000: the full stacked problem has 400,008
  unknowns; run it with ``--generic-windows 100000`` to time it at full size), and its
  time scaled linearly to ``--windows`` for the ratio (a lower bound on its time there:
  its iterations do not get fewer with more windows).

Both start from the same theta (each gain 40 % off); the generic solver starts its goals
at the observed end positions, calibrate's inverse at its default (zeros). Printed: wall
time on one thread, outer iterations, the largest relative error of theta, the error in
units of calibrate's reported standard deviation, and the ratio of times.
"""

from __future__ import annotations

import argparse
import time
import warnings

import casadi as ca
import numpy as np
import scipy.sparse as sp
from scipy.optimize import least_squares

import ohio_opt as oo

DT, A_MAX, GRAV, COUPLING, HORIZON = 0.05, 4.0, 9.81, 2.0, 3
JOINTS = 4
NAMES = tuple(f"{g}[{j}]" for g in ("kp", "kd") for j in range(JOINTS))
THETA_TRUE = np.array([12.0, 9.0, 7.0, 5.0, 2.5, 2.0, 1.6, 1.2])
THETA_START = THETA_TRUE * np.array([0.6, 1.4, 1.4, 0.6, 1.4, 0.6, 0.6, 1.4])


# Evaluations least_squares may spend (it stops earlier on its tolerances).
MAX_EVALUATIONS = 500


def system() -> tuple[oo.ExplicitPolicy, oo.Dynamics, list[ca.SX]]:
    s, u, a = ca.SX.sym("s", 2 * JOINTS), ca.SX.sym("u", JOINTS), ca.SX.sym("a", JOINTS)
    # Two vector symbols (one CasADi input each keeps the batched calls lean).
    kp, kd = ca.SX.sym("kp", JOINTS), ca.SX.sym("kd", JOINTS)
    syms = [kp, kd]
    q, v = s[:JOINTS], s[JOINTS:]
    act = A_MAX * ca.tanh((kp * (u - q) - kd * v) / A_MAX)
    pol = oo.ExplicitPolicy(state=s, goal=u, action=act, params=syms)
    # A chain of pendulums, each joint pulled toward its neighbours.
    pull = ca.vertcat(*[sum(ca.sin(q[j] - q[i]) for j in (i - 1, i + 1) if 0 <= j < JOINTS)
                        for i in range(JOINTS)])
    v_next = v + DT * (a - GRAV * ca.sin(q) + COUPLING * pull)
    dyn = oo.Dynamics(state=s, action=a, next_state=ca.vertcat(q + DT * v_next, v_next))
    return pol, dyn, syms


def data(n: int, noise: float, seed: int = 0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    pol, dyn, _ = system()
    rng = np.random.default_rng(seed)
    S = np.column_stack([rng.uniform(-1, 1, (n, JOINTS)), rng.uniform(-2, 2, (n, JOINTS))])
    U = S[:, :JOINTS] + rng.uniform(-0.6, 0.6, (n, JOINTS))
    inv = oo.derive_inverse(pol, dyn, horizon=HORIZON)
    ST = inv.forward(S, U, params=np.tile(THETA_TRUE, (n, 1)))
    return S, U, ST + noise * rng.standard_normal(ST.shape)


def generic(S: np.ndarray, ST: np.ndarray) -> tuple[np.ndarray, float, int]:
    """least_squares over (theta, all goals) with the exact sparse Jacobian."""
    pol, dyn, syms = system()
    inv = oo.derive_inverse(pol, dyn, horizon=HORIZON)
    fm = inv._fmap
    theta_sym = ca.vertcat(*fm.p)  # kp then kd: the order of NAMES
    f = ca.Function("g", [fm.z, fm.u, theta_sym],
                    [fm.y, ca.jacobian(fm.y, fm.u), ca.jacobian(fm.y, theta_sym)])
    n, ny, nu, k = S.shape[0], 2 * JOINTS, JOINTS, 8
    fmap = f.map(n, "serial")
    rows = np.repeat(np.arange(n * ny), nu)
    cols = (k + np.repeat(np.arange(n), ny * nu).reshape(n, ny, nu) * nu
            + np.arange(nu)[None, None, :]).reshape(-1)

    def evaluate(x: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        theta, goals = x[:k], x[k:].reshape(n, nu)
        y, ju, jt = fmap(S.T, goals.T, np.tile(theta[:, None], (1, n)))
        return (np.asarray(y).T, np.asarray(ju).reshape(ny, n, nu).transpose(1, 0, 2),
                np.asarray(jt).reshape(ny, n, k).transpose(1, 0, 2))

    def fun(x: np.ndarray) -> np.ndarray:
        return (evaluate(x)[0] - ST).reshape(-1)

    def jac(x: np.ndarray) -> sp.csr_matrix:
        _, ju, jt = evaluate(x)
        goal_part = sp.csr_matrix((ju.reshape(-1), (rows, cols)), shape=(n * ny, k + n * nu))
        theta_part = sp.csr_matrix((jt.reshape(-1), (np.repeat(np.arange(n * ny), k),
                                                     np.tile(np.arange(k), n * ny))),
                                   shape=(n * ny, k + n * nu))
        return (goal_part + theta_part).tocsr()

    x0 = np.concatenate([THETA_START, ST[:, :JOINTS].reshape(-1)])
    t0 = time.perf_counter()
    out = least_squares(fun, x0, jac=jac, method="trf", tr_solver="lsmr", x_scale="jac",
                        ftol=1e-12, xtol=1e-12, gtol=1e-12, max_nfev=MAX_EVALUATIONS)
    return out.x[:k], time.perf_counter() - t0, int(out.nfev)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--windows", type=int, default=100_000)
    ap.add_argument("--generic-windows", type=int, default=10_000)
    ap.add_argument("--noise", type=float, default=1e-3)
    args = ap.parse_args()
    pol, dyn, syms = system()
    S, _, ST = data(args.windows, args.noise)
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", oo.IdentifiabilityWarning)
        res = oo.calibrate(pol, dyn, {"states": S, "targets": ST}, parameters=syms,
                           initial=THETA_START, horizon=HORIZON)
    t_cal = time.perf_counter() - t0
    rel = np.abs(res.theta - THETA_TRUE) / THETA_TRUE
    z = np.abs(res.theta - THETA_TRUE) / res.theta_std
    print(f"calibrate, {args.windows} windows: {t_cal:.2f} s, {res.iterations} outer "
          f"iterations ({res.message}), rank {res.rank}/8")
    for nm, v, e, sd, zz in zip(NAMES, res.theta, THETA_TRUE, res.theta_std, z, strict=True):
        print(f"  {nm:6s} {v:9.5f} (true {e:5.2f}) ± {sd:.2e}  |err|/std {zz:4.2f}")
    print(f"  max relative error {rel.max():.2e}; max |err|/std {z.max():.2f}")
    m = args.generic_windows
    S_g, ST_g = S[:m], ST[:m]
    theta_g, t_gen, nfev = generic(S_g, ST_g)
    rel_g = np.abs(theta_g - THETA_TRUE) / THETA_TRUE
    print(f"least_squares (stacked, {m} windows, {8 + JOINTS * m} unknowns): {t_gen:.2f} s, "
          f"{nfev} evaluations; max relative error {rel_g.max():.2e}")
    t0 = time.perf_counter()
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", oo.IdentifiabilityWarning)
        res_m = oo.calibrate(pol, dyn, {"states": S_g, "targets": ST_g}, parameters=syms,
                             initial=THETA_START, horizon=HORIZON)
    t_cal_m = time.perf_counter() - t0
    rel_m = np.abs(res_m.theta - THETA_TRUE) / THETA_TRUE
    print(f"calibrate on the same {m} windows: {t_cal_m:.2f} s; max relative error "
          f"{rel_m.max():.2e}; |theta - least_squares| max "
          f"{np.abs(res_m.theta - theta_g).max():.2e}")
    print(f"ratio at {m} windows: least_squares / calibrate = {t_gen / t_cal_m:.1f}x")
    scaled = t_gen * args.windows / m
    print(f"ratio at {args.windows} windows (least_squares scaled linearly from {m}): "
          f"{scaled:.1f} s / {t_cal:.2f} s = {scaled / t_cal:.1f}x")


if __name__ == "__main__":
    main()
