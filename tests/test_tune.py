"""Tuning: the cost and its objectives, their gradients (against finite differences, and
batch against members), failed members, the optimiser loop with its checkpoint, the parameter files,
the CLI and the figures."""

import functools
import json
import math

import diffrax
import equinox as eqx
import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest
from jax.flatten_util import ravel_pytree

import fatjax
from fatjax import statistics
from fatjax import tune as tuning
from fatjax.cli import main
from fatjax.loss import Cost, Objective

from .gradients import check_against_central_differences
from .tracing import CountingBasis

NAMES = ("a", "b", "rate", "gamma", "delta", "width", "weight", "dhat0")


def _smooth_setup(kind="running"):
    """A small, smooth case: every tunable parameter of an `ExponentialGain` controller
    is positive and matters (delta > 0 with the tanh term, a W that is not I). `kind`
    picks the objective; `tol = 0.3` puts the converged one's sigmoid where these
    members end (final errors 0.1 to 1)."""
    gain = fatjax.ExponentialGain(a=jnp.array([1.0, 1.5, 0.5]), b=jnp.array([0.2, 0.1, 0.3]), rate=0.5, t0=0.5)
    controller = fatjax.FATController(
        fatjax.Polynomial(1),
        gain,
        delta=0.1,
        gamma=0.7,
        robust=fatjax.Tanh(0.3),
        weight=jnp.array([[1.2, 0.1, 0.0], [0.1, 0.9, 0.05], [0.0, 0.05, 1.1]]),
        dhat0=jnp.array([[0.1, -0.1, 0.05], [0.0, 0.02, -0.03]]),
    )
    system = fatjax.Unicycle()
    cost = Cost(1.0, 0.1, 2.0, dhat_weight=0.5, kind=kind, tol=0.3)
    objective = Objective(
        system, cost, 1.0, n_points=3, options=fatjax.SolveOptions(rtol=1e-10, atol=1e-10, max_steps=2000)
    )
    return system, controller, objective


X0S = jnp.array([[1.0, 0.5, 0.4], [-0.5, 1.0, -0.8], [0.3, -0.7, 1.2]])


@functools.cache  # `smooth` and `every_objective` share the running one's compiles
def _differentiable(kind):
    system, controller, objective = _smooth_setup(kind)
    start = tuning.tunable_values(controller, system, NAMES)

    def parameterise(theta):
        return fatjax.with_values(controller, tuning.constrain(theta, start, controller))

    def batch(theta, x0s):
        return jnp.mean(jax.vmap(lambda x0: objective.member(parameterise(theta), x0).total)(x0s))

    return {
        "theta": tuning.unconstrain(start, controller),
        "objective": objective,
        "batch": jax.jit(batch),
        "plain_grad": jax.jit(jax.grad(batch)),  # of the mean, taken as is
        # What `tune` steps with: members' gradients apart, failed ones masked.
        "value_and_grad": eqx.filter_jit(lambda theta, x0s: objective.value_and_grad(parameterise, theta, x0s)),
    }


@pytest.fixture(scope="module")
def smooth():
    return _differentiable("running")


@pytest.fixture(scope="module", params=["running", "terminal", "converged"])
def every_objective(request):
    return _differentiable(request.param)


def _flat(tree):
    return ravel_pytree(tree)[0]


def test_constrain_inverts_unconstrain():
    system, controller, _ = _smooth_setup()
    start = tuning.tunable_values(controller, system, NAMES)
    back = tuning.constrain(tuning.unconstrain(start, controller), start, controller)
    for name in NAMES:
        np.testing.assert_allclose(back[name], start[name], rtol=1e-12, atol=1e-15)
    # Structural zeros stay zero however theta moves; W stays symmetric positive definite.
    gain = fatjax.paper.unicycle_gain()
    controller = fatjax.FATController(gain=gain)
    values = tuning.tunable_values(controller, system, ("a", "weight"))
    theta = {"a": jnp.array([0.3, -2.0, 5.0]), "weight": jnp.array([[-3.0, 0, 0], [4.0, 2.0, 0], [-1.0, 0.5, 0.1]])}
    moved = tuning.constrain(theta, values, controller)
    assert moved["a"][2] == 0 and np.all(moved["a"][:2] > 0)
    np.testing.assert_allclose(moved["weight"], moved["weight"].T)
    assert np.all(np.linalg.eigvalsh(np.asarray(moved["weight"])) > 0)


def test_gradient_matches_central_differences(every_objective):
    smooth = every_objective
    theta = smooth["theta"]
    flat, unflatten = ravel_pytree(theta)
    (loss, members), gradient = smooth["value_and_grad"](theta, X0S)
    gradient = ravel_pytree(gradient)[0]
    assert not np.any(members.failed)
    # The same loss as the plain batch, to rounding: the gradient's program rounds its
    # forward pass differently, and the PI step control carries a last-digit difference
    # along the step sequence (diffrax's integral controller forgets it in one step).
    np.testing.assert_allclose(loss, smooth["batch"](theta, X0S), rtol=1e-12)
    assert np.all(np.isfinite(gradient))
    assert np.count_nonzero(gradient == 0) == 3  # only the unused upper triangle of W's factor
    h = 1e-4
    rng = np.random.default_rng(0)
    # Every coordinate along its own axis would be 2 * 33 solves; random directions test
    # all of them at once, and one unit vector per parameter keeps each one honest.
    directions = [rng.normal(size=flat.size) for _ in range(3)]
    offsets = np.cumsum([0] + [np.size(leaf) for leaf in jax.tree.leaves(theta)])[:-1]
    directions += [np.eye(flat.size)[i] for i in offsets]
    for direction in directions:
        direction = jnp.asarray(direction)
        up = smooth["batch"](unflatten(flat + h * direction), X0S)
        down = smooth["batch"](unflatten(flat - h * direction), X0S)
        finite_difference = (up - down) / (2 * h)
        exact = gradient @ direction
        assert abs(exact - finite_difference) <= 1e-4 * abs(exact), (exact, finite_difference)


def test_forward_mode_gives_the_reverse_gradient(smooth):
    """`options.adjoint = diffrax.ForwardMode()` switches `value_and_grad` to `jacfwd`."""
    theta = smooth["theta"]
    objective = smooth["objective"]
    forward = eqx.tree_at(lambda o: o.options, objective, objective.options.replace(adjoint=diffrax.ForwardMode()))
    system, controller, _ = _smooth_setup("running")
    start = tuning.tunable_values(controller, system, NAMES)

    def parameterise(theta):
        return fatjax.with_values(controller, tuning.constrain(theta, start, controller))

    (loss, _), gradient = eqx.filter_jit(lambda t, x: forward.value_and_grad(parameterise, t, x))(theta, X0S)
    (reference_loss, _), reference = smooth["value_and_grad"](theta, X0S)
    assert loss == pytest.approx(float(reference_loss), rel=1e-12)
    np.testing.assert_allclose(_flat(gradient), _flat(reference), rtol=1e-8, atol=1e-12)


def test_grad_of_batch_mean_is_mean_of_member_grads(smooth):
    theta = smooth["theta"]
    _, members = smooth["value_and_grad"](theta, X0S)
    np.testing.assert_allclose(_flat(smooth["plain_grad"](theta, X0S)), _flat(members), rtol=1e-10, atol=1e-12)


def test_failed_member_costs_the_penalty_and_keeps_the_gradient_finite(every_objective):
    smooth = every_objective
    # A NaN initial state cannot be solved (simulate checks only concrete values, and
    # these are traced): that member fails inside the batch.
    theta, penalty = smooth["theta"], smooth["objective"].cost.failure_penalty
    first_two, last = X0S.at[2].set(jnp.nan), X0S.at[:2].set(jnp.nan)
    (loss, members), gradient = smooth["value_and_grad"](theta, first_two)
    (loss_last, _), gradient_last = smooth["value_and_grad"](theta, last)
    assert members.failed.tolist() == [False, False, True]
    assert np.all(np.isfinite(_flat(gradient))) and np.all(np.isfinite(_flat(gradient_last)))
    # The two batches split the members: a failed member adds the penalty to the loss and
    # exactly nothing to the gradient.
    np.testing.assert_allclose(loss + loss_last, smooth["batch"](theta, X0S) + penalty, rtol=1e-12)
    np.testing.assert_allclose(
        _flat(gradient) + _flat(gradient_last), _flat(smooth["plain_grad"](theta, X0S)), rtol=1e-10
    )
    # Taken as is, the gradient of the mean is NaN: 0 * NaN inside the failed solve.
    assert not np.all(np.isfinite(_flat(smooth["plain_grad"](theta, first_two))))


def test_objectives_are_what_they_say():
    # Each member's total is its objective's formula of that member's own parts; the
    # log error is a smooth max: at most m^(1/p) above the largest |e_j|, never below it.
    _, _, running = _smooth_setup("running")
    setup = _smooth_setup()
    controller = setup[1]
    _, base = running(controller, X0S)
    errors = np.max(np.abs(np.asarray(setup[0].error(base.final_state))), axis=-1)
    assert np.all(base.log_error >= np.log(errors)) and np.all(base.log_error <= np.log(errors) + math.log(3) / 8)
    np.testing.assert_allclose(base.total, base.running + base.terminal + 0.5 * base.final_dhat**2, rtol=1e-12)
    _, terminal = _smooth_setup("terminal")[2](controller, X0S)
    np.testing.assert_allclose(terminal.total, base.log_error + 0.5 * base.final_dhat**2, rtol=1e-12)
    _, converged = _smooth_setup("converged")[2](controller, X0S)
    count = 1 / (1 + np.exp(-(base.log_error - np.log(0.3))))
    np.testing.assert_allclose(converged.total, count + 0.5 * base.final_dhat**2, rtol=1e-12)
    assert 0.0 < np.min(count) and np.max(count) < 1.0  # every member where the sigmoid has a slope
    # The floor: a member at the origin costs log(floor) (tol / 10 by default), finite.
    near = fatjax.loss.log_error(jnp.zeros(3), jnp.asarray(1e-3), jnp.asarray(8.0))
    assert near == pytest.approx(math.log(1e-3) + math.log(3) / 8)
    # Failed members cost what not converging costs, by default, whatever the objective.
    assert float(Cost(kind="running").failure_penalty) == 1e4
    assert float(Cost(kind="terminal").failure_penalty) == pytest.approx(math.log(1e3))
    assert float(Cost(kind="converged").failure_penalty) == 1.0
    assert float(Cost(kind="converged", tol=0.02).floor) == pytest.approx(0.002)
    with pytest.raises(ValueError, match="kind must be one of running, terminal, converged"):
        Cost(kind="bogus")
    with pytest.raises(ValueError, match="scale must be finite and > 0"):
        Cost(kind="converged", scale=0.0)


def test_wilson_interval():
    # Against values computed by hand (Wilson 1927; e.g. Newcombe 1998, Table I).
    assert statistics.wilson_interval(0, 10) == pytest.approx((0.0, 0.2775), abs=1e-4)
    assert statistics.wilson_interval(5, 10) == pytest.approx((0.2366, 0.7634), abs=1e-4)
    assert statistics.wilson_interval(10, 10) == pytest.approx((0.7225, 1.0), abs=1e-4)
    assert statistics.wilson_interval(38, 256) == pytest.approx((0.1100947, 0.1971752), abs=1e-6)
    with pytest.raises(ValueError, match="successes must"):
        statistics.wilson_interval(11, 10)


def test_tune_lowers_the_loss_checkpoints_resumes_and_compiles_once(tmp_path):
    system = fatjax.Unicycle()
    controller = fatjax.FATController(
        CountingBasis(fatjax.Polynomial(1)), fatjax.paper.unicycle_gain(), robust=fatjax.Sign()
    )
    objective = Objective(system, Cost(1.0, 0.01, 10.0), 1.5, n_points=5, options=fatjax.SolveOptions(max_steps=500))
    sampler = fatjax.box_batches([-2.0, -2.0, -1.0], [2.0, 2.0, 1.0], 4)
    optimizer = optax.adam(0.1)
    checkpoint = tmp_path / "best.json"
    # A fresh batch each step: the losses are of different batches, so both ends are
    # measured again on the first one (a forward evaluation that compiles too).
    fresh = tuning.tune(
        objective, controller, "a,b,gamma", sampler, steps=3, optimizer=optimizer, clip=None, progress=False
    )
    # (the first batch's loss inside the restarts' vmapped step and alone: equal to rounding)
    assert fresh.initial_loss == pytest.approx(fresh.loss_history[0], rel=1e-12)
    assert fresh.final_loss <= fresh.initial_loss * (1 + 1e-12)
    traced = CountingBasis.traces[0]
    # A fixed batch of the same shape, with the same optimiser: no new compile.
    first = tuning.tune(
        objective,
        controller,
        "a,b,gamma",
        sampler(jax.random.PRNGKey(0)),
        steps=8,
        optimizer=optimizer,
        clip=None,
        callbacks=[tuning.Checkpoint(checkpoint)],
        progress=False,
    )
    assert CountingBasis.traces[0] == traced
    assert isinstance(first.controller.robust, fatjax.Tanh)  # tuned with the smooth term
    assert len(first.loss_history) == first.steps == 8
    assert first.final_loss == min(first.loss_history) < first.initial_loss == first.loss_history[0]
    assert first.loss_history[1] != fresh.loss_history[1]
    assert list(first.values) == ["a", "b", "gamma"]
    saved, meta = tuning.read_params(checkpoint)
    assert meta["step"] == first.best_step and meta["loss"] == first.final_loss
    for name in first.values:
        np.testing.assert_allclose(saved[name], first.values[name])
    # Resuming continues the history from the checkpoint, still without compiling.
    again = tuning.tune(
        objective,
        controller,
        "a,b,gamma",
        sampler(jax.random.PRNGKey(0)),
        steps=11,
        optimizer=optimizer,
        clip=None,
        callbacks=[tuning.Checkpoint(checkpoint, resume=True)],
        progress=False,
    )
    assert CountingBasis.traces[0] == traced
    assert again.loss_history[:8] == first.loss_history and again.steps == 11
    assert again.final_loss <= first.final_loss
    tuned = tuning.load_params(checkpoint, controller, system)
    np.testing.assert_allclose(tuned.gain.a, again.values["a"])
    np.testing.assert_allclose(tuned.gamma, again.values["gamma"])
    # The default optimiser (Adam, clipped) is built once per setting: a second call with
    # the same settings compiles nothing.
    batch = sampler(jax.random.PRNGKey(1))
    tuning.tune(objective, controller, "a,b,gamma", batch, steps=2, learning_rate=0.01, progress=False)
    traced = CountingBasis.traces[0]
    tuning.tune(objective, controller, "a,b,gamma", batch, steps=2, learning_rate=0.01, progress=False)
    assert CountingBasis.traces[0] == traced


def _restart_setup():
    system = fatjax.Unicycle()
    controller = fatjax.FATController(CountingBasis(fatjax.Polynomial(1)), fatjax.paper.unicycle_gain())
    objective = Objective(system, Cost(1.0, 0.01, 10.0), 1.0, n_points=3, options=fatjax.SolveOptions(max_steps=500))
    sampler = fatjax.box_batches([-2.0, -2.0, -1.0], [2.0, 2.0, 1.0], 4)
    return objective, controller, sampler(jax.random.key(0)), sampler(jax.random.key(1))


def test_a_first_batch_that_fails_entirely_stops_tuning_with_what_to_change():
    # Five steps cannot reach t1 = 1: every rollout fails, the loss is a flat penalty.
    system = fatjax.Unicycle()
    objective = Objective(system, Cost(1.0, 0.01, 10.0), 1.0, n_points=3, options=fatjax.SolveOptions(max_steps=5))
    batch = fatjax.box_batches([-2.0, -2.0, -1.0], [2.0, 2.0, 1.0], 4)(jax.random.key(0))
    controller = fatjax.paper.unicycle().controller
    with pytest.raises(ValueError, match="every rollout of the first batch failed.*max_steps.*now 5"):
        tuning.tune(objective, controller, "a,b,gamma", batch, steps=3, progress=False)


def test_restarts_run_side_by_side_in_one_program_and_the_validation_batch_picks_the_winner(tmp_path):
    objective, controller, batch, validation = _restart_setup()
    tune = functools.partial(
        tuning.tune, objective, controller, "a,b,gamma", batch, learning_rate=0.1, clip=None, key=jax.random.key(3)
    )
    checkpoint, resume = tuning.Checkpoint(tmp_path / "c.json"), tuning.Checkpoint(tmp_path / "c.json", resume=True)
    single = tune(steps=4, progress=False)
    traced = CountingBasis.traces[0]
    several = tune(steps=4, restarts=3, validation=validation, callbacks=[checkpoint], progress=False)
    # One more trace for the three restarts' step, not three; and the validation costs.
    assert CountingBasis.traces[0] - traced <= 2
    assert len(several.restarts) == 3 and several.validated
    # Restart 0 starts from the given values: it is the single-start run (to rounding).
    np.testing.assert_allclose(several.restarts[0].loss_history, single.loss_history, rtol=1e-9)
    starts = [run.loss_history[0] for run in several.restarts]
    assert len(set(starts)) == 3  # the others start from perturbations
    # The winner is the restart with the lowest loss on the validation batch, computed here alone.
    scores = [
        float(objective(fatjax.with_values(several.controller, run.values), validation)[0]) for run in several.restarts
    ]
    np.testing.assert_allclose([run.score for run in several.restarts], scores, rtol=1e-9)
    assert several.winner == int(np.argmin(scores))
    assert several.values == several.restarts[several.winner].values
    assert several.loss_history == several.restarts[several.winner].loss_history
    # The checkpoint holds every restart; its params are the lowest training loss's.
    _, meta = tuning.read_params(tmp_path / "c.json")
    assert len(meta["restarts"]) == 3
    assert meta["loss"] == min(run.best_loss for run in several.restarts)
    # Resuming with another number of restarts is refused, naming both.
    with pytest.raises(ValueError, match="holds 3 restarts, not the 2 asked for"):
        tune(steps=4, restarts=2, callbacks=[resume], progress=False)
    resumed = tune(steps=6, restarts=3, validation=validation, callbacks=[resume], progress=False)
    for before, after in zip(several.restarts, resumed.restarts):
        assert after.loss_history[:4] == before.loss_history and len(after.loss_history) == 6


def test_early_stopping_is_a_callback_and_callbacks_are_checked():
    objective, controller, batch, _ = _restart_setup()
    # A learning rate so small that no step improves the loss by a relative 10 %: stops
    # after `patience` steps without one.
    result = tuning.tune(
        objective,
        controller,
        "a",
        batch,
        steps=20,
        learning_rate=1e-6,
        callbacks=[tuning.EarlyStopping(3, min_delta=0.1)],
        progress=False,
    )
    assert result.stopped_early and result.steps == 3
    with pytest.raises(TypeError, match="callbacks must be fatjax.tune callbacks"):
        tuning.tune(objective, controller, "a", batch, steps=1, callbacks=[print], progress=False)
    with pytest.raises(ValueError, match="patience"):
        tuning.EarlyStopping(0)


@pytest.mark.parametrize("options, name", [(dict(restarts=0), "restarts"), (dict(spread=0.0), "spread")])
def test_bad_restart_arguments_fail_eagerly(options, name):
    objective, controller, batch, _ = _restart_setup()
    with pytest.raises(ValueError, match=name):
        tuning.tune(objective, controller, "a", batch, steps=1, progress=False, **options)
    with pytest.raises(TypeError, match="key"):
        tuning.tune(objective, controller, "a", batch, steps=1, progress=False, key=0)


# Each baseline on the plant its law is for, with the parameters `tune` moves in it.
BASELINES = {
    # Starts whose headings stay inside (-pi, pi): where one crosses, the wrapped heading
    # error has a kink (the tuning guide, "The gradient").
    "polar": (
        fatjax.Unicycle,
        lambda: fatjax.PolarUnicycle(),
        "gamma,k,h",
        [[-1.0, 0.5, 0.4], [-0.5, 1.0, -0.8], [0.3, -0.7, 1.2]],
    ),
    "samson": (
        lambda: fatjax.ChainedForm(3),
        lambda: fatjax.SamsonChained(),
        "k1,rate,excitation,frequency",
        [[0.5, 0.3, 0.4], [-0.4, 0.6, -0.2], [0.2, -0.5, 0.6]],
    ),
    "plain": (
        fatjax.Unicycle,
        lambda: fatjax.ProjectedFeedback(_smooth_setup()[1].gain),
        "a,b,rate",
        [[1.0, 0.5, 0.4], [-0.5, 1.0, -0.8], [0.3, -0.7, 1.2]],
    ),
}


@pytest.mark.parametrize("name", sorted(BASELINES))
def test_baseline_gradient_matches_central_differences_and_tune_lowers_the_loss(name):
    make_system, make_controller, names, x0s = BASELINES[name]
    system, controller, x0s = make_system(), make_controller(), jnp.array(x0s)
    # Samson's law has kinks where u1 = 0 (|u1|). Across a kink the derivative of the
    # discrete solve differs from that of the exact flow by about the solver's error there
    # (up to 1e-4 relative, measured at this rtol, whatever the difference step), against
    # O(1) for a wrong gradient.
    objective = Objective(
        system,
        Cost(1.0, 0.1, 2.0),
        1.5,
        n_points=3,
        options=fatjax.SolveOptions(rtol=1e-12, atol=1e-12, max_steps=4000),
    )
    gradient = check_against_central_differences(objective, controller, names, x0s, h=1e-4, rtol=1e-4)
    assert np.all(gradient != 0)  # every parameter moves the cost
    result = tuning.tune(objective, controller, names, x0s, steps=6, learning_rate=0.1, progress=False)
    assert type(result.controller) is type(controller) and list(result.values) == names.split(",")
    assert result.final_loss == min(result.loss_history) < result.initial_loss
    np.testing.assert_allclose(float(objective(result.controller, x0s)[0]), result.final_loss, rtol=1e-10)


def test_tunable_names_fit_the_controller():
    assert tuning.tunable(fatjax.paper.unicycle().controller) == (
        "a",
        "b",
        "rate",
        "gamma",
        "delta",
        "width",
        "weight",
        "dhat0",
    )
    assert tuning.tunable(fatjax.FATController(gain=2.0)) == ("k", "gamma", "delta", "width", "weight", "dhat0")
    assert tuning.tunable(fatjax.ProjectedFeedback(2.0)) == ("k",)
    assert tuning.tunable(fatjax.SamsonChained()) == ("k1", "rate", "excitation", "frequency")
    assert set(tuning.TUNABLE) == {"FATController", "ProjectedFeedback", "PolarUnicycle", "SamsonChained"}
    with pytest.raises(TypeError, match="controller must be a fatjax controller with tunable parameters"):
        tuning.tunable(object())


def _cli_tune(out, capsys, *options):
    """`fatjax tune unicycle` on a tiny budget, its JSON; the parameters go to `out`."""
    argv = [
        "tune",
        "unicycle",
        "--steps",
        "3",
        "--batch",
        "2",
        "--heldout",
        "3",
        "--t1",
        "0.5",
        "--max-steps",
        "500",
        "--json",
        "--out",
        str(out),
        *options,
    ]
    assert main(argv) == 0
    return json.loads(capsys.readouterr().out)


def test_baseline_params_save_load_and_the_cli(tmp_path, capsys):
    out = tmp_path / "polar.json"
    info = _cli_tune(out, capsys, "--controller", "polar")
    assert info["controller"] == "polar" and set(info["params"]) == {"gamma", "k", "h"}
    assert set(info["heldout"]) == {"start", "tuned"}  # no sign term to put back
    setup = fatjax.paper.unicycle(t1=0.5)
    polar = tuning.load_params(out, fatjax.PolarUnicycle(), setup.system)
    for name, value in info["params"].items():
        np.testing.assert_allclose(getattr(polar, name), value)
    assert main(["simulate", "unicycle", "--controller", "polar", "--t1", "0.5", "--json", "--params", str(out)]) == 0
    loaded = json.loads(capsys.readouterr().out)
    reference = fatjax.simulate(setup.system, polar, setup.x0, 0.5)
    np.testing.assert_allclose(loaded["final_state"], reference.final_state, rtol=1e-6)
    # The file says which controller it was tuned for: it loads into no other.
    with pytest.raises(ValueError, match="holds parameters of a PolarUnicycle, not of a FATController"):
        tuning.load_params(out, setup.controller, setup.system)
    assert main(["simulate", "unicycle", "--t1", "0.5", "--params", str(out)]) == 2
    assert "holds parameters of a PolarUnicycle" in capsys.readouterr().err
    with pytest.raises(TypeError, match="only a FATController has a robust term"):
        fatjax.with_robust(polar, "sign")
    assert fatjax.smooth(polar) is polar


def test_evaluate_counts_failures_as_not_converged():
    system = fatjax.Unicycle()
    objective = Objective(system, Cost(), 1.0, n_points=3, options=fatjax.SolveOptions(max_steps=300))
    controller = fatjax.FATController(fatjax.Polynomial(0), 3.0, robust=fatjax.Tanh())
    x0s = jnp.array([[0.0, 0.0, 0.0], [1e-3, 0.0, 0.0], [jnp.nan, 0.0, 0.0]])
    report = tuning.evaluate(objective, controller, x0s, tol=0.01)
    assert report["failed"] == 1 and report["members"] == 3
    assert report["converged_fraction"] == pytest.approx(2 / 3)
    assert report["converged_fraction_ci95"] == pytest.approx(list(statistics.wilson_interval(2, 3)))
    assert report["final_errors"][2] == np.inf and report["final_errors"][0] == 0.0
    assert report["peak_input"]["max"] == pytest.approx(3e-3, rel=1e-6)


@pytest.mark.parametrize(
    "names, message",
    [
        ("bogus", "cannot tune 'bogus'"),
        ("k", "ConstantGain"),
        ("delta", "0 in every state"),
        ("a,a", "must not repeat"),
        ("", "at least one"),
    ],
)
def test_bad_names_fail_eagerly(names, message):
    setup = fatjax.paper.unicycle()
    with pytest.raises(ValueError, match=message):
        tuning.tunable_values(setup.controller, setup.system, names)


def test_bad_arguments_fail_eagerly(tmp_path):
    setup = fatjax.paper.unicycle()
    with pytest.raises(ValueError, match="x0s must have shape"):
        Objective(setup.system)(setup.controller, jnp.zeros((2, 5)))
    with pytest.raises(ValueError, match="state_weight"):
        Objective(setup.system, Cost(state_weight=jnp.ones(5)))
    with pytest.raises(ValueError, match="failure_penalty"):
        Cost(failure_penalty=0.0)
    with pytest.raises(TypeError, match="optax.GradientTransformation"):
        tuning.tune(Objective(setup.system), setup.controller, "a", jnp.zeros((2, 3)), optimizer="adam")
    with pytest.raises(TypeError, match="FATController"):
        tuning.tunable_values(object(), setup.system, "a")
    path = tmp_path / "bad.json"
    path.write_text(json.dumps({"format": "fatjax-params", "version": 1, "params": {"gamma": [1.0, -1.0, 1.0]}}))
    with pytest.raises(ValueError, match="'gamma' must be finite and > 0"):
        tuning.load_params(path, setup.controller, setup.system)
    path.write_text(json.dumps({"format": "fatjax-params", "version": 1, "params": {"gamma": [1.0, 1.0]}}))
    with pytest.raises(ValueError, match=r"shape \(3,\)"):
        tuning.load_params(path, setup.controller, setup.system)
    path.write_text("{}")
    with pytest.raises(ValueError, match="not a fatjax parameter file"):
        tuning.read_params(path)


def test_saved_params_load_into_simulate_and_the_cli(tmp_path, capsys):
    setup = fatjax.paper.unicycle(t1=0.5)
    path = tmp_path / "params.json"
    weight = np.array([[2.0, 0.5, 0.0], [0.5, 1.0, 0.0], [0.0, 0.0, 1.0]])
    tuning.save_params(path, {"a": [4.0, 6.0, 0.0], "gamma": [0.5, 0.5, 2.0], "weight": weight}, system="unicycle")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["params.json"]  # the temporary file was renamed
    # A failed held-out member's final error is inf: the file stores it as null, it does not fail.
    tuning.save_params(tmp_path / "meta.json", {"a": [4.0, 6.0, 0.0]}, heldout={"final_errors": [0.5, np.inf]})
    assert tuning.read_params(tmp_path / "meta.json")[1]["heldout"] == {"final_errors": [0.5, None]}
    with pytest.raises(ValueError):
        tuning.save_params(tmp_path / "nan.json", {"a": [np.nan, 6.0, 0.0]})
    controller = tuning.load_params(path, setup.controller, setup.system)
    np.testing.assert_allclose(controller.gain.a, [4.0, 6.0, 0.0])
    np.testing.assert_allclose(controller.weight, weight)
    assert main(["simulate", "unicycle", "--t1", "0.5", "--json"]) == 0
    paper = json.loads(capsys.readouterr().out)
    assert main(["simulate", "unicycle", "--t1", "0.5", "--json", "--params", str(path)]) == 0
    loaded = json.loads(capsys.readouterr().out)
    reference = fatjax.simulate(setup.system, controller, setup.x0, 0.5)
    np.testing.assert_allclose(loaded["final_state"], reference.final_state, rtol=1e-6)
    assert not np.allclose(loaded["final_state"], paper["final_state"])


def test_cli_tune_json(tmp_path, capsys):
    out = tmp_path / "tuned.json"
    info = _cli_tune(out, capsys, "--order", "1")
    assert {"initial_loss", "final_loss", "loss_history", "params", "heldout"} <= set(info)
    assert len(info["loss_history"]) == 3 and set(info["params"]) == {"a", "b", "gamma"}
    assert info["final_loss"] <= info["initial_loss"]
    values, meta = tuning.read_params(out)
    np.testing.assert_allclose(values["gamma"], info["params"]["gamma"])
    assert meta["system"] == "unicycle" and meta["controller"] == "FATController"
    assert info["objective"] == "running"
    # The tuned values stay in their constraints: Fig. 2's structural zeros of K (a's heading
    # entry, b's position entries) stay exactly 0, the rest and gamma stay positive.
    a, b, gamma = (np.asarray(info["params"][name]) for name in ("a", "b", "gamma"))
    assert a[2] == 0 and np.all(a[:2] > 0) and np.all(b[:2] == 0) and b[2] > 0 and np.all(gamma > 0)
    assert not np.allclose(a, fatjax.paper.unicycle_gain().a)  # and they moved
    # The file loads back into the controller tuned, and the held-out report is of the
    # held-out starts: drawn here again from the key that --seed 0 gives them (the third of
    # four: training, validation, held-out, restarts), uniform on the default box, and
    # evaluated on the objective the command builds from its defaults.
    setup = fatjax.paper.unicycle(order=1, t1=0.5)
    tuned = tuning.load_params(out, fatjax.smooth(setup.controller), setup.system)
    low, high = fatjax.default_box(setup.system)
    heldout = fatjax.box_batches(low, high, 3)(jax.random.split(jax.random.key(0), 4)[2])
    options = fatjax.OBJECTIVE_OPTIONS.replace(solver=fatjax.solvers.make_solver("tsit5"), max_steps=500)
    objective = Objective(setup.system, Cost(1.0, 0.01, 10.0, tol=0.05), 0.5, options=options)
    controllers = {"start": setup.controller, "tuned": tuned, "tuned_sign": fatjax.with_robust(tuned, "sign")}
    assert set(info["heldout"]) == set(controllers)
    for name, controller in controllers.items():
        report, published = tuning.evaluate(objective, controller, heldout), info["heldout"][name]
        assert published["members"] == 3 and published["tol"] == 0.05
        assert report["loss"] == pytest.approx(published["loss"], rel=1e-12)
        assert report["final_error_quantiles"] == pytest.approx(published["final_error_quantiles"], rel=1e-12)


def test_cli_tune_restarts(tmp_path, capsys):
    info = _cli_tune(tmp_path / "tuned.json", capsys, "--order", "1", "--restarts", "2", "--validation", "3")
    assert len(info["restarts"]) == 2 and info["winner"] in (0, 1) and info["chosen_on"] == "validation"
    for run in info["restarts"]:
        assert {"params", "best_loss", "validation"} <= set(run)
        assert {"loss", "converged_fraction", "converged_fraction_ci95"} <= set(run["validation"])
    assert info["params"] == info["restarts"][info["winner"]]["params"]
    # The winner is the restart with the lowest loss on the validation starts.
    assert info["winner"] == int(np.argmin([run["validation"]["loss"] for run in info["restarts"]]))
    assert info["restarts"][0]["params"] != info["restarts"][1]["params"]
    assert info["heldout_members"] == 3 and info["validation_members"] == 3 and info["seed"] == 0


@pytest.mark.parametrize("objective", ["terminal", "converged"])
def test_cli_tune_objectives(objective, tmp_path, capsys):
    info = _cli_tune(tmp_path / "tuned.json", capsys, "--order", "1", "--objective", objective, "--tol", "0.5")
    assert info["objective"] == objective and info["tol"] == 0.5
    assert set(info["params"]) == {"a", "b", "gamma", "dhat0"}  # the final-error objectives' default
    for name in ("start", "tuned", "tuned_sign"):
        e = info["heldout"][name]
        low, high = e["converged_fraction_ci95"]
        assert 0 <= low <= e["converged_fraction"] <= high <= 1 and e["tol"] == 0.5
    if objective == "converged":  # the loss is a smooth fraction not converged
        assert all(0 <= loss <= 1 for loss in info["loss_history"])


@pytest.mark.parametrize(
    "argv, message",
    [
        (["tune", "unicycle", "--tune", "bogus"], "cannot tune 'bogus'"),
        (["tune", "unicycle", "--steps", "0"], "expected an integer >= 1"),
        (["tune", "unicycle", "--resume"], "--resume needs --checkpoint"),
        (["tune", "brockett", "--controller", "polar"], "PolarUnicycle is a law for Unicycle plants"),
        (
            ["tune", "unicycle", "--controller", "polar", "--tune", "a"],
            "the parameters of PolarUnicycle are gamma, k, h",
        ),
    ],
)
def test_cli_bad_input_is_one_line_and_exit_2(argv, message, capsys):
    assert main(argv) == 2
    error = capsys.readouterr().err
    assert message in error and len(error.strip().splitlines()) == 1


def test_figures():
    import matplotlib

    matplotlib.use("Agg")
    from fatjax import plot

    axis = plot.loss_curve([10.0, 5.0, 6.0, 2.0])
    assert len(axis.lines) == 2 and axis.get_yscale() == "log"
    np.testing.assert_allclose(axis.lines[1].get_ydata(), [10.0, 5.0, 5.0, 2.0])
    axis = plot.final_errors({"paper": [0.5, 2.0, np.inf], "tuned": [0.01, 0.02, 0.5]}, tol=0.05)
    assert len(axis.lines) == 3
    assert axis.lines[0].get_ydata().max() == pytest.approx(2 / 3)  # the failed member stays off the curve
