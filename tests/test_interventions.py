"""The latent interventions: the held-latent evaluator acts on the latent it is given, a policy that
reads its latent changes with it and one that cannot read it never does; the measures and the
difference CIs decide what they should on data whose answer is known."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jcpl_jax import envs
from jcpl_jax.config import RunConfig
from jcpl_jax.algorithm import agent as agent_lib
from jcpl_jax.algorithm import evaluation, methods
from jcpl_jax.measures import interventions, metrics


@pytest.fixture(scope="module")
def pendulum():
    config = RunConfig(env="pendulum")
    env = envs.from_config(config)
    agent = agent_lib.AgentDef.for_env(env, config.sac, config.encoder)
    return env, agent, config.encoder.context_list_size


def _evaluate(env, agent, h, label, params, held, trace=False):
    method = methods.make_method(label, env.contexts)
    evaluate = jax.jit(evaluation.make_evaluator(env, agent, 2, h, static_method=method, trace=trace,
                                                 hold_latent=True))
    contexts = jnp.asarray(env.contexts.eval, jnp.float32)
    stack = lambda t: jax.tree.map(lambda x: x[None], t)
    return evaluate(stack(params), methods.stack([method]), contexts, evaluation.eval_keys([0]),
                    jnp.zeros((1,), bool), jnp.asarray(held, jnp.float32)[None])


def _reads_only_its_latent(agent, params):
    """The actor's first layer sees the latent alone, strongly: its action is a function of it."""
    kernel = params.actor["params"]["MLP_0"]["Dense_0"]["kernel"]
    o = agent.obs_size + 1
    kernel = kernel.at[:o].set(0.0).at[o:].set(3.0 * jnp.sign(kernel[o:]))
    actor = {"params": {**params.actor["params"],
                        "MLP_0": {**params.actor["params"]["MLP_0"],
                                  "Dense_0": {**params.actor["params"]["MLP_0"]["Dense_0"], "kernel": kernel}}}}
    return params.replace(actor=actor)


def test_a_held_latent_is_acted_on_at_every_step(pendulum):
    env, agent, h = pendulum
    params = agent_lib.init(agent, jax.random.PRNGKey(0), methods.make_method("jcpl", env.contexts)).params
    c, L = len(env.contexts.eval), agent.encoder_cfg.latent_size
    held = np.arange(c * L, dtype=np.float32).reshape(c, L) / 10
    out = _evaluate(env, agent, h, "jcpl", params, held, trace=True)
    np.testing.assert_array_equal(np.asarray(out.trace[0]), np.broadcast_to(held[:, None, None], out.trace.shape[1:]))


def test_a_policy_that_reads_its_latent_changes_with_it_and_one_that_cannot_never_does(pendulum):
    env, agent, h = pendulum
    c, L = len(env.contexts.eval), agent.encoder_cfg.latent_size
    up, down = np.full((c, L), 2.0), np.full((c, L), -2.0)
    jcpl = _reads_only_its_latent(agent, agent_lib.init(agent, jax.random.PRNGKey(1),
                                                        methods.make_method("jcpl", env.contexts)).params)
    a, b = (np.asarray(_evaluate(env, agent, h, "jcpl", jcpl, x).returns) for x in (up, down))
    assert np.all(a != b)  # every episode: the same keys, another latent, another return
    hidden = agent_lib.init(agent, jax.random.PRNGKey(1), methods.make_method("hidden", env.contexts)).params
    a, b = (np.asarray(_evaluate(env, agent, h, "hidden", hidden, x).returns) for x in (up, down))
    np.testing.assert_array_equal(a, b)


def test_held_latents_are_own_mirrored_and_mean():
    latents = np.random.default_rng(0).normal(size=(3, 5, 4, 2)).astype(np.float32)  # runs, C, episodes, L
    held = evaluation.held_latents(latents)
    own = latents.mean(2)
    np.testing.assert_allclose(held["own"], own, rtol=1e-6)
    np.testing.assert_allclose(held["swapped"][:, 0], own[:, 4], rtol=1e-6)
    np.testing.assert_allclose(held["mean"][:, 3], own.mean(1), rtol=1e-6)


def _returns(own_shift: float, seeds: int = 8):
    rng = np.random.default_rng(0)
    base = rng.normal(-500, 50, size=(seeds, 6, 3))
    return {"inferred": {"jcpl": base + own_shift}, "own": {"jcpl": base + own_shift},
            "swapped": {"jcpl": base}, "mean": {"jcpl": base + own_shift / 2}}


def test_measures_name_a_latent_the_policy_uses_and_a_tie_that_shows_nothing():
    contexts = np.linspace(1, 6, 6)
    latents = {"jcpl": np.broadcast_to(contexts[None, :, None, None], (8, 6, 3, 2)).copy()}
    used = interventions.measures(_returns(100.0), latents, contexts, reps=500)["jcpl"]
    point, low, high = used["own_minus_swapped"]
    assert point == pytest.approx(100.0) and low > 0
    assert "uses a latent" in used["reading"]
    assert used["latent_spread"][0] == pytest.approx(1.0)
    assert used["probe_r2"][0] == pytest.approx(1.0)
    tie = interventions.measures(_returns(0.0), latents, contexts, reps=500)["jcpl"]
    assert tie["own_minus_swapped"] == (0.0, 0.0, 0.0)
    assert "no difference" in tie["reading"]
    assert "| pendulum | jcpl |" in interventions.table([{"env": "pendulum", "interventions": {"jcpl": used}}])


def test_a_latent_that_carries_no_context_has_no_spread_and_no_probe():
    rng = np.random.default_rng(1)
    contexts = np.linspace(1, 6, 6)
    noise = rng.normal(size=(8, 6, 20, 2))
    assert np.all(interventions.latent_spread(noise) < 0.2)
    assert np.all(interventions.probe_r2(noise, contexts) < 0.2)
    assert np.isnan(interventions.latent_spread(np.zeros((2, 6, 3, 2)))).all()  # `hidden`'s zeros
    assert np.isnan(interventions.probe_r2(np.zeros((2, 6, 3, 2)), contexts)).all()


def test_iqm_difference_is_the_difference_of_iqms_and_its_ci_separates_only_separated_methods():
    rng = np.random.default_rng(0)
    a, b = rng.normal(1.0, 0.1, (10, 5)), rng.normal(0.0, 0.1, (12, 5))
    point, low, high = metrics.iqm_difference(a, b, reps=500)
    assert point == pytest.approx(metrics.iqm(a) - metrics.iqm(b))
    assert 0 < low < point < high
    same = metrics.iqm_difference(a, a + rng.normal(0, 0.01, a.shape), reps=500)
    assert same[1] < 0 < same[2]
    b[:, 2] = np.nan  # a degenerate context: left out of both
    assert metrics.iqm_difference(a, b, reps=100)[0] == pytest.approx(metrics.iqm(a[:, [0, 1, 3, 4]]) -
                                                                     metrics.iqm(b[:, [0, 1, 3, 4]]))


@pytest.mark.parametrize("interval, margin, expected", [
    ((1.0, 0.5, 1.5), None, "reproduced"), ((-1.0, -1.5, -0.5), None, "contradicted"),
    ((0.1, -0.2, 0.4), None, "inconclusive"), ((0.0, -0.05, 0.05), 0.1, "reproduced"),
    ((0.5, 0.2, 0.8), 0.1, "contradicted"), ((0.05, -0.05, 0.2), 0.1, "inconclusive"),
    ((float("nan"),) * 3, None, "inconclusive")])
def test_verdicts_follow_the_difference_ci(interval, margin, expected):
    assert metrics.verdict(interval, margin) == expected
