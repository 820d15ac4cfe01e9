"""An independent numpy/scipy implementation of the FAT closed loop (eqs. 1-18).

Written from the paper's equations with plain numpy; it imports nothing of fatjax's
math, so agreement with it checks fatjax rather than fatjax against itself.
"""

import numpy as np
from scipy.integrate import solve_ivp


def unicycle_G(x):
    c, s = np.cos(x[2]), np.sin(x[2])
    return np.array([[c, 0.0], [s, 0.0], [0.0, 1.0]])


def rolling_ball_G(x, R):
    sp, cp, cv, tv = np.sin(x[4]), np.cos(x[4]), np.cos(x[3]), np.tan(x[3])
    return np.array(
        [[0.0, R, 0.0], [-R, 0.0, 0.0], [-sp / cv, -cp / cv, 0.0], [-cp, sp, 0.0], [-sp * tv, -cp * tv, -1.0]]
    )


def pseudoinverse(G, W=None):
    """Weighted pseudoinverse (eq. 3); for W = I by SVD (numpy's pinv), which stays
    accurate near the ball's singularity where the normal equations would not."""
    if W is None:
        return np.linalg.pinv(G)
    return np.linalg.solve(G.T @ W @ G, G.T @ W)


def paper_gain(kind):
    if kind == "unicycle":
        return lambda t: np.array([5.0, 5.0, np.exp(t + 0.5) / 50])
    return lambda t: np.exp(t + 0.5) * np.array([1 / 10, 1 / 10, 1 / 10, 1 / 2, 1 / 25])


def fat_closed_loop(G_of_x, gain, order, m, *, delta=0.0, gamma=1.0, W=None, xi=None):
    """The right-hand side of the augmented state `(x, dhat)` flattened for scipy."""

    def rhs(t, state):
        x, dhat = state[:m], state[m:].reshape(order + 1, m)
        psi = t ** np.arange(order + 1)
        ustar = -gain(t) * x - psi @ dhat - delta * np.sign(x)
        G = G_of_x(x)
        u = pseudoinverse(G, W) @ ustar
        xdot = G @ u + (0.0 if xi is None else xi(t, x))
        return np.concatenate([xdot, (gamma * np.outer(psi, x)).ravel()])

    return rhs


def simulate(rhs, x0, order, t1, ts, rtol=1e-10, atol=1e-12):
    m = len(x0)
    y0 = np.concatenate([np.asarray(x0, float), np.zeros((order + 1) * m)])
    sol = solve_ivp(rhs, (0.0, t1), y0, t_eval=ts, method="DOP853", rtol=rtol, atol=atol)
    assert sol.success, sol.message
    return sol.y[:m].T


def unicycle_fat_euler_maruyama(x0s, order, t1, sigma, dt, rng, gain=None):
    """Final states of the paper's unicycle under FAT with additive process noise
    `dx = (G u) dt + sigma dW`, by Euler-Maruyama with step `dt`, all members at once
    (`x0s` of shape `(B, 3)`), `dhat(0) = 0`, the Brownian increments from `rng`.
    For `W = I` the unicycle's `G*` is `G^T`, so `x' = G G^T u*`."""
    gain = paper_gain("unicycle") if gain is None else gain
    x = np.array(x0s, dtype=float)
    dhat = np.zeros((x.shape[0], order + 1, 3))
    steps = int(round(t1 / dt))
    for k in range(steps):
        t = k * dt
        psi = t ** np.arange(order + 1)
        ustar = -gain(t) * x - np.einsum("i,bij->bj", psi, dhat)
        c, s = np.cos(x[:, 2]), np.sin(x[:, 2])
        along = c * ustar[:, 0] + s * ustar[:, 1]  # v = G^T u*, first entry
        xdot = np.stack([c * along, s * along, ustar[:, 2]], axis=1)
        dhat = dhat + dt * psi[None, :, None] * x[:, None, :]
        x = x + dt * xdot + sigma * np.sqrt(dt) * rng.standard_normal(x.shape)
    return x


def unicycle_final_error(final):
    """`max_j |e_j|` per row of unicycle states `(B, 3)`, the heading wrapped to [-pi, pi)."""
    heading = np.abs((final[:, 2] + np.pi) % (2 * np.pi) - np.pi)
    return np.maximum(np.abs(final[:, :2]).max(axis=1), heading)
