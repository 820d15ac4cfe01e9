"""A study's steady-state throughput against what a user could run instead, and against its
number of members.

    python benchmarks/baselines.py [--quick | --smoke] [--out DIR]

Each of the paper's closed loops (Fig. 2 / Fig. 4 gains, N = 2, delta = 0, R = 1, t1 = 10 s)
from the same members (the default box, key 0), at rtol 1e-6, atol 1e-8, with fatjax's PI
step control wherever the peer has one, saving the same 101-point grid:

- `fatjax.montecarlo` with its defaults (every CPU device, lockstep groups), and with
  `solving=fatjax.Independent()` at the largest size;
- plain `jax.vmap(diffrax.diffeqsolve)`: the closed loop in `jax.numpy`, diffrax's Tsit5,
  one call over every member, as a user would write it;
- benchmarks/numba_baseline.py: Tsit5 written out in numba, `prange` over members;
- at the largest size, Python loops of scipy's `solve_ivp` (RK45, LSODA) and of
  python-control's `input_output_response` over a few members (a loop's cost is linear in
  its members).

Throughput is members over the median of repeated calls after a first that compiles. Every
peer's final states are checked against fatjax's. The ratios (`time_vs_*`) are fatjax's time
for the same members over the peer's: below 1, fatjax is faster. Draws
`throughput_vs_members.png` into DIR.
"""

from __future__ import annotations

import os
import sys

import jax

jax.config.update("jax_enable_x64", True)

import diffrax  # noqa: E402
import jax.numpy as jnp  # noqa: E402
import numpy as np  # noqa: E402

sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
import _common  # noqa: E402

_common.use_cpu_cores()

import fatjax  # noqa: E402
from fatjax import _defaults  # noqa: E402

T1, RTOL, ATOL, N_POINTS = 10.0, 1e-6, 1e-8, 101
# The gains K(t) = A + B e^(t + 0.5) of Figs. 2 and 4.
GAINS = {
    "unicycle": (np.array([5.0, 5.0, 0.0]), np.array([0.0, 0.0, 1 / 50])),
    "rolling-ball": (np.zeros(5), np.array([1 / 10, 1 / 10, 1 / 10, 1 / 2, 1 / 25])),
}
SIZES = {"full": {"unicycle": (256, 1024, 4096), "rolling-ball": (64, 256, 512)}}
SIZES["quick"] = {"unicycle": (256, 1024), "rolling-ball": (64, 256)}
SIZES["smoke"] = {"unicycle": (16,), "rolling-ball": (8,)}


def _velocity(system: str, xp, x, w):
    """`P(x) u*`, each plant's closed form for W = I, written out by hand."""
    if system == "unicycle":
        c, s = xp.cos(x[2]), xp.sin(x[2])
        v = c * w[0] + s * w[1]  # u = G^T u*
        return c * v, s * v, w[2]
    sp, cp, s, c = xp.sin(x[4]), xp.cos(x[4]), xp.sin(x[3]), xp.cos(x[3])  # the ball, R = 1, eq. (30)
    g, e = 2.0, 1 + c**2
    off = sp * cp * s**2 / (g * e)
    p11 = (c**2 + sp**2 + cp**2 * c**2) / (g * e)
    p22 = (2 - s**2 - sp**2 * s**2) / (g * e)
    p13, p23, p14, p24 = -cp * c / e, sp * c / e, sp / g, cp / g
    return (
        p11 * w[0] + off * w[1] + p13 * w[2] + p14 * w[3],
        off * w[0] + p22 * w[1] + p23 * w[2] + p24 * w[3],
        p13 * w[0] + p23 * w[1] + w[2] / e,
        p14 * w[0] + p24 * w[1] + w[3] / g,
        w[4],
    )


def jax_field(system: str):
    """The closed loop of eqs. (11)-(13), (18), (20)-(22) in plain `jax.numpy`, on `(x, dhat)`."""
    a, b = GAINS[system]

    def field(t, state, args):
        x, dhat = state
        psi = jnp.stack([jnp.ones_like(t), t, t * t])
        ustar = -(a + b * jnp.exp(t + 0.5)) * x - psi @ dhat
        return jnp.stack(_velocity(system, jnp, x, ustar)), psi[:, None] * x[None, :]

    return field


def numpy_field(system: str):
    """The same closed loop in numpy, on the flat `(x, dhat.ravel())`, for scipy."""
    a, b = GAINS[system]
    m = len(a)

    def field(t, y):
        x, dhat = y[:m], y[m:].reshape(3, m)
        psi = np.array([1.0, t, t * t])
        ustar = -(a + b * np.exp(t + 0.5)) * x - psi @ dhat
        return np.concatenate([_velocity(system, np, x, ustar), (psi[:, None] * x[None, :]).ravel()])

    return field


def plain_diffrax(system: str):
    """`jax.vmap(diffrax.diffeqsolve)` over every member in one call: final states and steps."""
    m = len(GAINS[system][0])
    term, saveat = diffrax.ODETerm(jax_field(system)), diffrax.SaveAt(ts=jnp.linspace(0.0, T1, N_POINTS))
    controller = diffrax.PIDController(rtol=RTOL, atol=ATOL, pcoeff=_defaults.PCOEFF, icoeff=_defaults.ICOEFF)
    options = dict(saveat=saveat, stepsize_controller=controller, max_steps=_defaults.STUDY_MAX_STEPS, throw=False)

    def one(x0):
        solution = diffrax.diffeqsolve(term, diffrax.Tsit5(), 0.0, T1, None, (x0, jnp.zeros((3, m))), **options)
        return solution.ys[0][-1], solution.stats["num_steps"]

    return jax.jit(jax.vmap(one))


def _fatjax_row(setup, n, repeats, solving=None) -> tuple[dict, fatjax.MonteCarloResult]:
    quiet = fatjax.Execution(progress=False)
    study = lambda: fatjax.montecarlo(
        *setup[:2], None, n, key=jax.random.key(0), t1=T1, n_points=N_POINTS, solving=solving, execution=quiet
    )
    first = study()
    times = [study().seconds for _ in range(repeats)]
    return {"traj_per_s": n / float(np.median(times)), "compile_s": first.compile_seconds, "run_s": times}, first


def _peer_row(solve, n, repeats, reference) -> dict:
    final, timing = _common.steady(solve, repeats)
    diff = float(np.max(np.abs(np.asarray(final) - reference)))
    return {"traj_per_s": n / timing["run_s_median"], "compile_s": timing["compile_s"], "max_final_diff": diff}


def _loop(solve, x0s, reference) -> dict:
    """`solve(x0) -> final x` over the rows of `x0s` in a Python loop."""
    finals, seconds = _common.timed(lambda: [solve(x0)[: reference.shape[1]] for x0 in x0s])
    diff = float(np.max(np.abs(np.asarray(finals) - reference[: len(x0s)])))
    return {"traj_per_s": len(x0s) / seconds, "members": len(x0s), "max_final_diff": diff}


def _loops(system, x0s, reference) -> dict:
    from scipy.integrate import solve_ivp

    field, ts = numpy_field(system), np.linspace(0.0, T1, N_POINTS)
    y0 = lambda x0: np.concatenate([x0, np.zeros(3 * len(x0))])  # noqa: E731
    ivp = lambda x0, method: solve_ivp(field, (0, T1), y0(x0), method=method, t_eval=ts, rtol=RTOL, atol=ATOL).y[:, -1]
    rows = {f"scipy solve_ivp {m} loop": _loop(lambda x0: ivp(x0, m), x0s, reference) for m in ("RK45", "LSODA")}
    if not _common.have("control"):
        rows["python-control loop"] = _common.skipped("control")
        return rows
    import control

    closed = control.nlsys(lambda t, x, u, params: field(t, x), None, inputs=0, states=4 * len(x0s[0]))
    response = lambda x0: control.input_output_response(  # noqa: E731
        closed, ts, 0.0, y0(x0), solve_ivp_kwargs=dict(rtol=RTOL, atol=ATOL)
    ).states[:, -1]
    rows["python-control loop"] = _loop(response, x0s, reference)
    return rows


def run_plant(system: str, sizes, repeats: int, subset: int) -> dict:
    setup = fatjax.zoo.SETUPS[system](t1=T1)
    plain = plain_diffrax(system)
    out = {"sizes": {}}
    for n in sizes:
        rows = {}
        rows["fatjax"], study = _fatjax_row(setup, n, repeats)
        x0s, reference = study.x0, study.final_state
        rows["plain vmap(diffeqsolve)"] = _peer_row(lambda: plain(jnp.asarray(x0s))[0], n, repeats, reference)
        if _common.have("numba"):
            import numba_baseline

            solve = lambda: numba_baseline.solve(x0s, system=system)["final_state"]  # noqa: E731
            rows["numba"] = _peer_row(solve, n, repeats, reference)
        out["sizes"][str(n)] = {"steps_median": float(np.median(study.num_steps)), "rows": rows}
    rows["fatjax, Independent()"] = _fatjax_row(setup, n, repeats, fatjax.Independent())[0]
    rows |= _loops(system, np.asarray(x0s)[:subset], np.asarray(reference))
    mine = rows["fatjax"]["traj_per_s"]
    fastest = max((k for k in rows if k.startswith("scipy")), key=lambda k: rows[k]["traj_per_s"])
    peers = {"plain_diffrax": "plain vmap(diffeqsolve)", "numba": "numba", "python_control": "python-control loop"}
    out["time_vs"] = {key: rows[k]["traj_per_s"] / mine for key, k in peers.items() if "traj_per_s" in rows.get(k, {})}
    out["time_vs"]["scipy"] = rows[fastest]["traj_per_s"] / mine
    out |= {"members": n, "fastest_scipy": fastest}
    return out


def run(quick: bool = False, smoke: bool = False, out: str | None = None) -> dict:
    if not _common.have("scipy"):
        return _common.skipped("scipy")
    mode = "smoke" if smoke else "quick" if quick else "full"
    repeats, subset = {"full": (3, 16), "quick": (2, 4), "smoke": (1, 1)}[mode]
    results = {system: run_plant(system, sizes, repeats, subset) for system, sizes in SIZES[mode].items()}
    if out is not None:
        plot(results, os.path.join(out, "throughput_vs_members.png"))
    return results


def plot(results: dict, path: str) -> None:
    plt = _common.pyplot()
    figure, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 4), squeeze=False)
    for axis, (system, plant) in zip(axes[0], results.items()):
        sizes = [int(n) for n in plant["sizes"]]
        for label in plant["sizes"][str(sizes[0])]["rows"]:
            axis.loglog(sizes, [plant["sizes"][str(n)]["rows"][label]["traj_per_s"] for n in sizes], "o-", label=label)
        for label, row in plant["sizes"][str(sizes[-1])]["rows"].items():
            if "loop" in label and "traj_per_s" in row:
                axis.axhline(row["traj_per_s"], linestyle=":", color="gray")
                axis.annotate(label, (sizes[0], row["traj_per_s"]), fontsize=7, va="bottom")
        axis.set(title=system, xlabel="members", ylabel="members solved a second (steady state)")
        axis.grid(True, which="both", alpha=0.3)
        axis.legend(fontsize=8)
    figure.tight_layout()
    figure.savefig(path, dpi=110)
    plt.close(figure)


if __name__ == "__main__":
    _common.script_main(__doc__, run, "baselines")
