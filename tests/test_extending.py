"""What CONTRIBUTING.md shows: a new objective, a new way of solving a study's members, a
new stopping rule and a new study, each one class or one function in the user's own file,
with no other module touched."""

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import fatjax
from fatjax._engine import Engine, Study
from fatjax.loss import AbstractCriterion, Cost, Objective
from fatjax.tune import tune

T1 = 2.0


@dataclasses.dataclass(frozen=True)
class EnoughConverged(fatjax.AbstractStoppingRule):
    """Stop once `count` members have converged: one class is a new stopping rule."""

    count: int

    def stop(self, converged, successful, members):
        return converged >= self.count


class FinalDistance(AbstractCriterion):
    """`x(t1)^T Q_f x(t1)` alone: one class is a new objective."""

    failure_penalty = 1e3

    def __call__(self, parts, cost):
        return parts.terminal


def test_a_new_objective():
    setup = fatjax.paper.unicycle()
    x0s = jnp.array([[1.0, 1.0, 0.5], [-1.0, 2.0, -1.0]])
    new = Objective(setup.system, Cost(0.0, 0.0, 1.0, kind=FinalDistance()), t1=T1, n_points=5)
    # With no running weights, the running objective is the final distance too.
    running = Objective(setup.system, Cost(0.0, 0.0, 1.0), t1=T1, n_points=5)
    loss, members = new(setup.controller, x0s)
    assert float(new.cost.failure_penalty) == 1e3
    np.testing.assert_allclose(loss, running(setup.controller, x0s)[0], rtol=1e-12)
    np.testing.assert_allclose(members.total, members.terminal, rtol=1e-12)
    result = tune(new, setup.controller, ("a",), x0s, steps=3, progress=False)
    assert result.final_loss < result.initial_loss


@dataclasses.dataclass(frozen=True)
class OneAfterAnother(fatjax.AbstractSolving):
    """Each member of a device's share solved in turn (`lax.map` of `fatjax.simulate`), not
    side by side: one class is a new way of solving a study's members."""

    def solve_share(self, draw, reduce, controller, indices, *, t1, ts, options, noise):
        def member(index):
            x0, system, _ = draw(index)
            return reduce(x0, fatjax.simulate(system, controller, x0, t1, ts=ts, n_points=ts.shape[0], options=options))

        return jax.lax.map(member, indices)

    def lanes(self, group):
        return 1  # no member's numbers depend on another's

    def with_noise(self):
        raise ValueError("noise needs solving=fatjax.Independent()")

    def describe(self, group):
        return {"lockstep": False, "lockstep_group": None, "one_after_another": True}


def test_a_new_way_of_solving():
    setup = fatjax.paper.unicycle(t1=T1)
    common = dict(key=jax.random.key(0), t1=T1, execution=fatjax.Execution(chunk_size=8, progress=False))
    result = fatjax.montecarlo(setup.system, setup.controller, None, 12, solving=OneAfterAnother(), **common)
    assert result.config["one_after_another"] and result.n_failed == 0
    # Each member is its own rollout, as `simulate` alone gives it.
    for i in (0, 11):
        alone = fatjax.simulate(setup.system, setup.controller, result.x0[i], T1, n_points=result.ts.size)
        np.testing.assert_allclose(result.final_state[i], alone.final_state, rtol=1e-9, atol=1e-12)
    with pytest.raises(ValueError, match="Independent"):  # it says noise does not fit it, before anything runs
        noise = fatjax.ProcessNoise(0.01)
        fatjax.montecarlo(setup.system, setup.controller, None, 12, solving=OneAfterAnother(), noise=noise, **common)


def test_a_new_stopping_rule():
    setup = fatjax.paper.unicycle(t1=T1)
    execution = fatjax.Execution(chunk_size=8, progress=False)
    common = dict(key=jax.random.key(0), t1=T1, tol=0.5, solving=fatjax.Independent(), execution=execution)
    stopped = fatjax.montecarlo(setup.system, setup.controller, None, 64, stop=EnoughConverged(3), **common)
    fixed = fatjax.montecarlo(setup.system, setup.controller, None, 64, **common)
    converged = np.cumsum(fixed.converged)
    first = 8 * int(np.ceil((np.argmax(converged >= 3) + 1) / 8))  # the first look (every 8) with 3
    assert stopped.n == first < 64
    np.testing.assert_array_equal(stopped.final_state, fixed.final_state[:first])


def _final_heading(problem, key, indices):
    """A new study is a member function: member `i` from `fold_in(key, i)`, reduced on device."""
    system, controller, t1 = problem

    def member(index):
        theta0 = jax.random.uniform(jax.random.fold_in(key, index), (), minval=-jnp.pi, maxval=jnp.pi)
        rollout = fatjax.simulate(system, controller, jnp.array([1.0, 1.0, theta0]), t1, n_points=2)
        return {"theta0": theta0, "theta1": rollout.final_state[2]}

    return jax.vmap(member)(indices)


def test_a_new_study():
    setup = fatjax.paper.unicycle(t1=T1)
    study = Study(_final_heading, (setup.system, setup.controller, jnp.asarray(T1)), jax.random.key(1))
    engine = Engine(20, config={"study": "final heading"}, execution=fatjax.Execution(progress=False), per_device=8)
    records = engine.records(study)
    computed, _ = engine.run("chunk", study, records)
    assert computed == 20 and records.done.all()
    theta0, theta1 = records.members["theta0"], records.members["theta1"]
    # The heading loop is closed on itself (notebook 6): theta(t1) / theta0 is one number.
    ratio = theta1 / theta0
    assert np.ptp(ratio) < 1e-5 * np.max(np.abs(ratio))
