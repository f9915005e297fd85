"""Lap-time references from the drone's own limits: for any track, and Track Alpha's circle form.

`race_bound(track)` is the minimum race time of a point mass with the drone's mass-normalised
thrust limit F = thrust_to_weight * g (any direction) and gravity, starting at rest at the start
and reaching every gate of the race in order (laps unrolled). Drag, wind, motor lag, attitude
dynamics and the direction of crossing are left out.

Why it bounds the drone from below: the drone's centre of mass obeys x'' = f - g z with the
thrust f along the body axis and |f| <= F, so every lap the drone flies (drag-free) is a path of
this point mass and can be no faster than the point mass's optimum. Dropping the attitude, the
motor lag and the crossing direction only removes constraints. With `through="aperture"` the
point mass may reach each gate anywhere in its aperture less the drone's radius (where the env
counts a pass), which makes the optimum a lower bound of every drag-free lap the env counts. With
`through="centre"` (the default) it must reach each gate's centre: a lower bound of drag-free
laps through the gate centres, and on Track Alpha the figure that agrees with the seed's 2.98 s
(`track_alpha_lap_bound`: the same point mass held to the circle). Drag is left out although it
can help to brake, so for heavy braking the figure is optimistic rather than a strict bound.

How it is solved (NumPy only; ~1 s for 10 gates, ~10 s for 32 on a 2-core CPU). Thrust is
piecewise constant on N equal pieces of the race (PIECES_PER_GATE a gate). For fixed passage
times (fractions r of the race) and passage points, the shortest race follows from one convex
problem: with time scaled by the race time T, the gates are reachable with |f| <= F iff
  1 / T^2 <= u* = min { F sum_k |(C^T mu)_k| - <mu, G> : <mu, D> = 1 },
the dual of the minimax-thrust problem, where C (n, N) maps each piece's thrust to the positions
at the passage times of a race of duration 1, D_j = gate_j - start and G_j = r_j^2 g z / 2. The
optimal thrust is F along the primer vector C^T mu (bang-bang, as Pontryagin's principle says).
|q| is smoothed to sqrt(|q|^2 + eps^2) and the problem solved by Newton's method; the thrust it
returns (|f| <= F) reaches every gate exactly, in the time that is reported. The passage times
and points are optimised by BFGS, with gradients from the envelope theorem (du*/dr_j = mu_j . v_j,
du*/dpoint_j = -u* mu_j).

What the number is, precisely: the race time of a feasible point-mass trajectory (so it is >= the
point mass's optimum P*, which is <= every drag-free drone lap) at a stationary point of the
passage times and points. It is P* itself if that stationary point is the global one, which is
not proven; the tests check it against closed forms (straight lines, out and back, to 1e-4) and
Track Alpha's circle. The piecewise-constant thrust costs < 0.02% at the default N (Track Alpha,
slalom_tight against 4x the pieces) and the smoothing a few 1e-5.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numpy as np

from icarus_jax.envs.course import TRACK_ALPHA_N_GATES, TRACK_ALPHA_RADIUS_M
from icarus_jax.envs.drone import GRAVITY_MPS2, DroneParams
from icarus_jax.envs.tracks import Track

THROUGH = ("centre", "aperture")
PIECES_PER_GATE = 24  # thrust pieces per race gate (at least MIN_PIECES)
MIN_PIECES = 240
_SMOOTHING = 1e-3  # relative smoothing of |q| in the dual (see min_time_through)


class MinTime(NamedTuple):
    time_s: float
    gate_times_s: np.ndarray  # (n,) when each gate is reached
    thrust_mps2: np.ndarray  # (N, 3) mass-normalised thrust on each of N equal pieces of time_s


def race_bound(track: Track, params: DroneParams = DroneParams(), through: str = "centre") -> dict:
    """The point-mass lower bound of `track`'s race (all laps): race time, per-lap times, gate times."""
    if through not in THROUGH:
        raise ValueError(f"through={through!r}: must be one of {', '.join(THROUGH)}")
    pos, yaw, size = track.race_gates()
    slack = np.maximum(size / 2 - params.radius_m, 0.0) if through == "aperture" else np.zeros(len(yaw))
    # each gate's in-plane axes (sideways, up): where in the aperture the point may pass
    axes = np.zeros((len(yaw), 3, 2))
    axes[:, 0, 0], axes[:, 1, 0], axes[:, 2, 1] = -np.sin(yaw), np.cos(yaw), 1.0
    thrust = params.thrust_to_weight * GRAVITY_MPS2
    race_s, gate_s, _ = min_time_through(np.asarray(track.start_pos), pos, thrust, slack=slack, axes=axes)
    n = len(track.gates)
    lap_ends = np.concatenate([[0.0], gate_s[n - 1::n]])
    return {"race_s": race_s, "lap_s": np.diff(lap_ends).tolist(), "gate_times_s": gate_s.tolist(),
            "through": through, "thrust_mps2": thrust, "laps": track.laps}


def min_time_through(start, gates, thrust_mps2: float, gravity_mps2: float = GRAVITY_MPS2,
                     slack=None, axes=None, n_pieces: int | None = None,
                     max_iter: int = 400) -> MinTime:
    """Fastest time from rest at `start` (3,) through `gates` (n, 3) in order, |thrust| <= thrust_mps2.

    slack (n,) and axes (n, 3, 2): gate j may be reached at gates[j] + axes[j] @ o, |o_i| <= slack[j].
    n_pieces: thrust pieces (default PIECES_PER_GATE per gate, at least MIN_PIECES).
    """
    start, gates = np.asarray(start, float), np.asarray(gates, float)
    n = len(gates)
    slack = np.zeros(n) if slack is None else np.asarray(slack, float)
    axes = np.zeros((n, 3, 2)) if axes is None else np.asarray(axes, float)
    n_pieces = n_pieces or max(MIN_PIECES, PIECES_PER_GATE * n)
    g_up = np.array([0.0, 0.0, gravity_mps2])
    gaps = np.linalg.norm(np.diff(np.vstack([start, gates]), axis=0), axis=1)
    # Smoothing |q| by eps changes u* by at most F N eps = _SMOOTHING u_scale, where u_scale is
    # about the largest u* can be (the polyline through the gates, from rest, at |a| <= F + g);
    # the reported time, of the smoothed thrust that reaches the gates, is a few 1e-5 longer.
    u_scale = (thrust_mps2 + gravity_mps2) / (2.0 * max(gaps.sum(), 1e-3))
    eps = _SMOOTHING * u_scale / (thrust_mps2 * n_pieces)
    later = (np.arange(n)[None, :] <= np.arange(n)[:, None]).astype(float)  # [j, m]: m <= j
    warm = {"mu": None}

    def evaluate(x):
        """Race time and its gradient in x = (log segment durations (n), aperture angles (2 n))."""
        z, ang = x[:n], x[n:].reshape(n, 2)
        share = np.exp(z - z.max())
        r = np.cumsum(share) / share.sum()
        c_pos, c_vel = _basis(r, n_pieces)
        offset = slack[:, None] * np.sin(ang)
        d = gates + np.einsum("nij,nj->ni", axes, offset) - start
        grav = 0.5 * r[:, None] ** 2 * g_up
        u, mu, qhat, lam = _inner(c_pos, d, grav, thrust_mps2, eps, warm["mu"])
        if lam is None:  # a warm start too far away, or two passages at one instant
            u, mu, qhat, lam = _inner(c_pos, d, grav, thrust_mps2, eps)
            if lam is None:
                return math.inf, None, None, None
        vel = thrust_mps2 * (c_vel @ qhat) - r[:, None] * g_up  # at each passage, race of duration 1
        du_dr = np.sum(mu * vel, axis=1)
        dr_dz = (later - r[:, None]) * (share / share.sum())[None, :]
        du_dang = -u * np.einsum("nj,nji->ni", mu, axes) * slack[:, None] * np.cos(ang)
        grad_u = np.concatenate([dr_dz.T @ du_dr, du_dang.ravel()])
        return u ** -0.5, -0.5 * u ** -1.5 * grad_u, mu, (r, thrust_mps2 * qhat, lam ** -0.5)

    # Start: segment durations in proportion to their lengths, the first (from rest) doubled.
    z0 = np.log(np.maximum(gaps, 1e-3))
    z0[0] += math.log(2.0)
    x = np.concatenate([z0, np.zeros(2 * n)])
    t, grad, warm["mu"], r = evaluate(x)
    inv_hess = np.eye(len(x)) * 0.1
    for _ in range(max_iter):  # BFGS with a backtracking (Armijo) line search
        step_dir = -inv_hess @ grad
        if grad @ step_dir >= 0:
            inv_hess = np.eye(len(x)) * 0.1
            step_dir = -inv_hess @ grad
        step = 1.0
        while True:
            t2, grad2, mu2, r2 = evaluate(x + step * step_dir)
            if t2 <= t + 1e-4 * step * (grad @ step_dir) or step < 1e-10:
                break
            step *= 0.5
        if not t2 < t:
            break
        converged = t - t2 < 1e-7 * t
        s, y = step * step_dir, grad2 - grad
        x, t, grad, r, warm["mu"] = x + s, t2, grad2, r2, mu2
        if s @ y > 1e-14:
            rho, eye = 1.0 / (s @ y), np.eye(len(x))
            inv_hess = (eye - rho * np.outer(s, y)) @ inv_hess @ (eye - rho * np.outer(y, s)) + rho * np.outer(s, s)
        if converged:
            break
    # The thrust reaches the gates exactly in time 1 / sqrt(lam) (>= t by the smoothing's few 1e-6).
    r, thrust, t_feasible = r
    return MinTime(float(t_feasible), t_feasible * r, thrust)


def _basis(r: np.ndarray, n_pieces: int) -> tuple[np.ndarray, np.ndarray]:
    """Position and velocity (n, N) at times r (n,) per unit thrust on each of N pieces of [0, 1], from rest."""
    h = 1.0 / n_pieces
    since = r[:, None] - h * np.arange(n_pieces)[None, :]  # time since piece k began
    done, during = since >= h, (since > 0) & (since < h)
    c_pos = np.where(done, h * (since - 0.5 * h), np.where(during, 0.5 * since**2, 0.0))
    c_vel = np.where(done, h, np.where(during, since, 0.0))
    return c_pos, c_vel


def _pieces(c_pos: np.ndarray) -> np.ndarray:
    """Index (n,) of the piece in which each passage falls: the last with a nonzero coefficient."""
    return (c_pos.shape[1] - 1) - np.argmax(c_pos[:, ::-1] > 0, axis=1)


def _hessian(c_pos: np.ndarray, proj: np.ndarray, pieces: np.ndarray) -> np.ndarray:
    """sum_k c_jk c_lk proj_k (n, n, 3, 3) in O(N + n^2), without a large matrix product.

    Before passage j's piece K_j, c_jk = h (r_j - (k + 1/2) h) is affine in k, so the sum over the
    pieces before both passages is a combination of three prefix sums of proj; the piece min(K_j,
    K_l) is added as it is, and later pieces have c = 0 for one of the two.
    """
    n, n_pieces = c_pos.shape
    h = 1.0 / n_pieces
    mid = (np.arange(n_pieces) + 0.5)[:, None]
    flat = proj.reshape(n_pieces, 9)
    prefix = [np.concatenate([np.zeros((1, 9)), np.cumsum(mid**p * flat, axis=0)]) for p in range(3)]
    # r_j from c_pos in the passage's own piece: c = (r - K h)^2 / 2
    r = pieces * h + np.sqrt(2.0 * c_pos[np.arange(n), pieces])
    first = np.minimum(pieces[:, None], pieces[None, :])  # (n, n)
    rj, rl = r[:, None, None], r[None, :, None]
    hess = (h * h * rj * rl * prefix[0][first] - h**3 * (rj + rl) * prefix[1][first]
            + h**4 * prefix[2][first])
    rows = np.arange(n)
    hess += (c_pos[rows[:, None], first] * c_pos[rows[None, :], first])[..., None] * flat[first]
    return hess.reshape(n, n, 3, 3)


def _inner(c_pos, d, grav, thrust, eps, mu=None, max_iter=60):
    """min_mu F sum_k sqrt(|q_k|^2 + eps^2) - <mu, grav> s.t. <mu, d> = 1, q = c_pos^T mu.

    Newton's method on the (convex) problem, from a 1e6 (with a warm start `mu`: 1e2) times
    coarser smoothing down to `eps`. Returns the optimum u* (~ 1 / T^2), mu (n, 3), the thrust
    directions q / sqrt(|q|^2 + eps^2) (N, 3) of length <= 1, and lam: that thrust times F
    reaches the gates exactly in time 1 / sqrt(lam) (lam <= u*). lam is None if Newton failed.
    """
    n = len(d)
    pieces = _pieces(c_pos)
    if mu is None or np.sum(mu * d) <= 0:
        mu = d / np.sum(d * d)
        schedule = eps * 10.0 ** np.arange(6, -1, -1)
    else:
        mu, schedule = mu / np.sum(mu * d), [eps]
    kkt = np.zeros((3 * n + 1, 3 * n + 1))
    kkt[:3 * n, -1] = kkt[-1, :3 * n] = d.ravel()
    dd = np.sum(d * d)
    for e in schedule:
        def state(mu):
            """Objective, q, |q| smoothed, gradient, and the optimality residual (its norm)."""
            q = c_pos.T @ mu
            s = np.sqrt(np.sum(q * q, 1) + e * e)
            grad = thrust * (c_pos @ (q / s[:, None])) - grav
            residual = np.linalg.norm(grad - (np.sum(grad * d) / dd) * d)
            return thrust * s.sum() - np.sum(mu * grav), q, s, grad.ravel(), residual

        now = state(mu)
        for _ in range(max_iter):
            psi, q, s, grad, residual = now
            qhat = q / s[:, None]
            proj = (np.eye(3)[None] - qhat[:, :, None] * qhat[:, None, :]) / s[:, None, None]
            hess = _hessian(c_pos, proj, pieces)  # (j, l, a, b)
            kkt[:3 * n, :3 * n] = thrust * hess.transpose(0, 2, 1, 3).reshape(3 * n, 3 * n)
            try:
                step_dir = np.linalg.solve(kkt, np.concatenate([-grad, [0.0]]))[:3 * n].reshape(n, 3)
            except np.linalg.LinAlgError:  # two passages at one instant
                return psi, mu, qhat, None
            decrement = -grad @ step_dir.ravel()
            step = 1.0
            while step > 1e-12:
                new = state(mu + step * step_dir)
                # Armijo on the objective; near the optimum, where the objective has no digits
                # left to show a decrease, on the optimality residual instead.
                if new[0] <= psi - 0.25 * step * decrement or (
                        new[4] < (1 - 0.25 * step) * residual and new[0] <= psi + 1e-13 * abs(psi)):
                    break
                step *= 0.5
            else:
                break  # no progress left at machine precision
            mu, now = mu + step * step_dir, new
            if now[4] <= 1e-9 * np.linalg.norm(grad):
                break
    psi, q, s, grad, residual = now
    qhat = q / s[:, None]
    # Optimality: F c_pos qhat - grav = lam d; check it, as Newton may stall from a poor start.
    lhs = thrust * (c_pos @ qhat) - grav
    lam = np.sum(lhs * d) / dd
    if not (lam > 0 and np.abs(lhs - lam * d).max() <= 1e-6 * lam * np.abs(d).max()):
        return psi, mu, qhat, None
    return psi, mu, qhat, lam


# -- Track Alpha on its circle -----------------------------------------------------------------

def min_time_on_circle(distance_m: float, radius_m: float, a_max: float, dt: float = 1e-4) -> float:
    """Fastest time to cover `distance_m` along a circle from rest with |a| <= a_max.

    The acceleration budget left after the centripetal part speeds the point up:
    dv/dt = sqrt(a_max^2 - (v^2 / R)^2), approaching v_max = sqrt(a_max R).
    """
    s = v = t = 0.0
    while s < distance_m:
        a_t = math.sqrt(max(a_max**2 - (v * v / radius_m) ** 2, 0.0))
        v_new = min(v + a_t * dt, math.sqrt(a_max * radius_m))
        step = 0.5 * (v + v_new) * dt
        if s + step >= distance_m:  # interpolate the last step
            return t + dt * (distance_m - s) / step
        s, v, t = s + step, v_new, t + dt
    return t


def track_alpha_lap_bound(params: DroneParams = DroneParams()) -> dict:
    """Track Alpha's bound with the point mass held to the 8 m circle (the seed's 2.98 s).

    a_max = g sqrt(TW^2 - 1) is the largest horizontal acceleration at constant altitude. The lap
    ends at the last gate: the start sits half a gate gap before gate 0, so the distance is
    (1 - 1/(2 n)) of the circumference. `race_bound` on Track Alpha, free to leave the circle
    between the gate centres, comes out 0.3% lower.
    """
    n, r = TRACK_ALPHA_N_GATES, TRACK_ALPHA_RADIUS_M
    distance = 2 * math.pi * r * (1 - 1 / (2 * n))
    a_max = params.max_accel_mps2
    return {"distance_m": distance, "a_max_mps2": a_max, "v_max_mps": math.sqrt(a_max * r),
            "lap_bound_s": min_time_on_circle(distance, r, a_max)}
