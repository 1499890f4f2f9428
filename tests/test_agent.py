"""Which parameters each method's losses reach, and which never move."""

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from jcpl_jax.config import EncoderConfig, SACConfig
from jcpl_jax.contexts import context_set
from jcpl_jax.algorithm import agent as agent_lib
from jcpl_jax.algorithm import methods
from jcpl_jax.algorithm.buffer import Transition

CTX = context_set("pendulum")
AGENT = agent_lib.AgentDef(3, 1, SACConfig(hidden_sizes=(32, 32)), EncoderConfig(context_list_size=5))
B, H = 16, 5


def _data(key):
    k = jax.random.split(key, 8)
    batch = Transition(obs=jax.random.normal(k[0], (B, 3)), action=jax.random.uniform(k[1], (B, 1), minval=-1),
                       reward=jax.random.normal(k[2], (B,)), next_obs=jax.random.normal(k[3], (B, 3)),
                       terminated=jnp.zeros((B,), bool), context=jax.random.uniform(k[4], (B,), minval=0.1))
    lists = Transition(obs=jax.random.normal(k[5], (B, H, 3)), action=jax.random.uniform(k[6], (B, H, 1)),
                       reward=jnp.zeros((B, H)), next_obs=jax.random.normal(k[7], (B, H, 3)),
                       terminated=jnp.zeros((B, H), bool), context=jnp.zeros((B, H)))
    return batch, lists, jnp.ones((B,), bool)


def _method(name, **options):
    return methods.make_method(name, CTX, **options)


CASES = {  # method, options -> (critic reaches encoder, actor reaches encoder, predictor reaches encoder)
    ("hidden", ()): (False, False, False),
    ("default", ()): (False, False, False),
    ("explicit", ()): (False, False, False),
    ("predictive", ()): (False, False, False),  # two-phase: psi is frozen while the policy learns
    ("predictive", (("predictive_variant", "concurrent"),)): (False, False, True),
    ("predictive", (("predictive_variant", "code"),)): (False, False, False),
    ("jcpl", ()): (True, False, False),  # the default: critic, as the authors' code
    ("jcpl", (("encoder_grad", "both"),)): (True, True, False),
    ("jcpl", (("encoder_grad", "actor"),)): (False, True, False),
    ("jcpl", (("encoder_grad", "policy"),)): (True, True, False),
}


def _norm(tree):
    return float(sum(jnp.sum(jnp.abs(x)) for x in jax.tree.leaves(tree)))


@pytest.mark.parametrize("specialised", [False, True])
@pytest.mark.parametrize("case", list(CASES), ids=lambda c: c[0] + "".join(f"-{v}" for _, v in c[1]))
def test_gradient_routing(case, specialised):
    name, options = case
    method = _method(name, **dict(options))
    if specialised:
        method = methods.specialise(method)
    state = agent_lib.init(AGENT, jax.random.PRNGKey(0), _method(name, **dict(options)))
    p = state.params
    batch, lists, valid = _data(jax.random.PRNGKey(1))
    losses = agent_lib.make_losses(AGENT)
    key = jax.random.PRNGKey(2)
    (_, _), (g_critic, g_enc_critic) = jax.value_and_grad(losses.critic, (0, 1), has_aux=True)(
        p.critic, p.encoder, p, batch, lists, valid, method, key)
    (_, _), (g_actor, g_enc_actor) = jax.value_and_grad(losses.actor, (0, 1), has_aux=True)(
        p.actor, p.encoder, p, batch, lists, valid, method, key)
    g_pred, g_enc_pred = jax.grad(losses.predictor, (0, 1))(p.predictor, p.encoder, batch, lists, valid,
                                                            method.predictor_trains_encoder)
    expected = CASES[case]
    reached = tuple(_norm(g) > 0 for g in (g_enc_critic, g_enc_actor, g_enc_pred))
    assert reached == expected
    assert _norm(g_critic) > 0 and _norm(g_actor) > 0 and _norm(g_pred) > 0


@pytest.mark.parametrize("encoder_grad, through_critic", [("both", True), ("actor", True), ("policy", False)])
def test_the_actor_loss_reaches_the_encoder_through_the_critics_input_only_where_the_option_says(
        encoder_grad, through_critic):
    """Oracle: the actor loss written out, with the critic's copy of the latent detached or not."""
    method = _method("jcpl", encoder_grad=encoder_grad)
    p = agent_lib.init(AGENT, jax.random.PRNGKey(0), method).params
    batch, lists, valid = _data(jax.random.PRNGKey(1))
    key = jax.random.PRNGKey(2)

    def oracle(encoder_params, through_critic=through_critic):
        from jcpl_jax.algorithm import networks

        latent = AGENT.latent(encoder_params, lists, valid)
        s_pi = AGENT.augment(batch.obs, batch.context, latent, method)
        action, logp = networks.sample_action(*AGENT.actor.apply(p.actor, s_pi), key)
        critic_latent = latent if through_critic else jax.lax.stop_gradient(latent)
        q = jnp.min(AGENT.critic.apply(p.critic, AGENT.augment(batch.obs, batch.context, critic_latent, method),
                                       action), 0)
        return jnp.mean(jnp.exp(p.log_alpha) * logp - q)

    losses = agent_lib.make_losses(AGENT)
    (_, _), g_enc = jax.value_and_grad(losses.actor, 1, has_aux=True)(
        p.actor, p.encoder, p, batch, lists, valid, method, key)
    expected = jax.grad(oracle)(p.encoder)
    chex.assert_trees_all_close(g_enc, expected, rtol=1e-5, atol=1e-7)
    # the two routes differ here, so the check above tells them apart
    flipped = jax.grad(lambda e: oracle(e, not through_critic))(p.encoder)
    assert _norm(jax.tree.map(lambda a, b: a - b, expected, flipped)) > 1e-3 * _norm(expected)


@pytest.mark.parametrize("hidden_sizes", [(8, 4), (48, 32)])  # fused multiply-sums; 48 x 32 > FUSED: GEMMs
def test_the_latent_is_the_mean_of_each_transitions_mlp_embedding(hidden_sizes):
    """Oracle: psi written out with matrix products on concat(s, a, s'), the mean over the list,
    0 for a list not valid (its context has no transitions yet); values and gradients with the same
    parameters."""
    from jcpl_jax.algorithm import networks

    encoder = networks.ContextEncoder(hidden_sizes, 2)
    _, lists, _ = _data(jax.random.PRNGKey(5))
    params = encoder.init(jax.random.PRNGKey(6), lists.obs[0], lists.action[0], lists.next_obs[0])
    valid = jnp.arange(B) % 3 != 0

    def oracle(params):
        p = params["params"]
        x = jnp.concatenate([lists.obs, lists.action, lists.next_obs], -1)  # (B, H, 7)
        for i in range(len(hidden_sizes)):
            x = jax.nn.relu(x @ p[f"hidden_{i}"]["kernel"] + p[f"hidden_{i}"]["bias"])
        e = x @ p["out"]["kernel"] + p["out"]["bias"]  # (B, H, 2)
        return jnp.where(valid[:, None], e.mean(-2), 0.0)

    def latent(params):
        return encoder.apply(params, lists.obs, lists.action, lists.next_obs, valid,
                             method=networks.ContextEncoder.latent)

    chex.assert_trees_all_close(latent(params), oracle(params), rtol=1e-5, atol=1e-6)
    assert float(jnp.abs(latent(params)[~valid]).max()) == 0.0 and float(jnp.abs(latent(params)[valid]).min()) > 0
    probe = jax.random.normal(jax.random.PRNGKey(8), (B, 2))
    grad = lambda f: jax.grad(lambda q: jnp.sum(f(q) * probe))(params)
    chex.assert_trees_all_close(grad(latent), grad(oracle), rtol=1e-4, atol=1e-6)
    empty = encoder.apply(params, lists.obs[:, :0], lists.action[:, :0], lists.next_obs[:, :0], valid,
                          method=networks.ContextEncoder.latent)
    assert empty.shape == (B, 2) and float(jnp.abs(empty).max()) == 0.0



def test_a_standardised_delta_encoder_is_the_papers_encoder_on_standardised_s_a_and_s_prime_minus_s():
    """`--encoder-input delta --encoder-norm warmup`: psi with its InputNorm fitted to data equals
    the paper's psi (the same layers) on ((s - m) / sd, (a - m) / sd, (s' - s - m) / sd), and no
    gradient reaches the scaling."""
    from jcpl_jax.algorithm import networks

    _, lists, _ = _data(jax.random.PRNGKey(5))
    lists = lists.replace(obs=3.0 + 10.0 * lists.obs)  # far from standard, so the scaling matters
    plain = networks.ContextEncoder((8, 4), 2)
    scaled = networks.ContextEncoder((8, 4), 2, delta=True, normalise=True)
    args = (lists.obs[0], lists.action[0], lists.next_obs[0])
    params = scaled.init(jax.random.PRNGKey(6), *args)
    assert set(params["params"]) == {"hidden_0", "hidden_1", "out", "norm"}
    inputs = jnp.concatenate(networks.encoder_inputs(lists.obs, lists.action, lists.next_obs, True), -1)
    inputs = inputs.reshape(-1, inputs.shape[-1])
    params = networks.fit_input_norm(params, inputs)
    m, sd = inputs.mean(0), inputs.std(0)
    d = lists.obs.shape[-1]
    z = (inputs - m) / sd
    np.testing.assert_allclose(z.mean(0), 0.0, atol=1e-5)
    valid = jnp.ones(B, bool)
    layers = {k: v for k, v in params["params"].items() if k != "norm"}
    standard = ((lists.obs - m[:d]) / sd[:d], (lists.action - m[d:-d]) / sd[d:-d],
                (lists.next_obs - lists.obs - m[-d:]) / sd[-d:])
    expected = plain.apply({"params": layers}, *standard, valid, method=networks.ContextEncoder.latent)
    latent = lambda p: scaled.apply(p, lists.obs, lists.action, lists.next_obs, valid,
                                    method=networks.ContextEncoder.latent)
    chex.assert_trees_all_close(latent(params), expected, rtol=1e-5, atol=1e-6)
    grads = jax.grad(lambda p: jnp.sum(latent(p) ** 2))(params)["params"]
    assert float(jnp.abs(grads["norm"]["shift"]).max()) == 0.0 and float(jnp.abs(grads["norm"]["scale"]).max()) == 0.0
    assert float(jnp.abs(grads["hidden_0"]["kernel"]).max()) > 0

def test_policy_ignores_the_encoder_unless_the_method_uses_a_latent():
    batch, lists, valid = _data(jax.random.PRNGKey(3))
    for name, uses in (("hidden", False), ("explicit", False), ("jcpl", True), ("predictive", True)):
        method = _method(name)
        params = agent_lib.init(AGENT, jax.random.PRNGKey(0), method).params
        other = agent_lib.init(AGENT, jax.random.PRNGKey(9), method).params.encoder
        act = lambda enc: AGENT.act(params.replace(encoder=enc), batch.obs, batch.context, lists, valid,
                                    method, jax.random.PRNGKey(4))
        assert (not np.allclose(act(params.encoder), act(other))) == uses, name


def test_explicit_sees_the_context_and_hidden_does_not():
    batch, lists, valid = _data(jax.random.PRNGKey(3))
    for name, uses in (("explicit", True), ("hidden", False), ("jcpl", False)):
        method = _method(name)
        params = agent_lib.init(AGENT, jax.random.PRNGKey(0), method).params
        act = lambda c: AGENT.act(params, batch.obs, c, lists, valid, method, jax.random.PRNGKey(4))
        assert (not np.allclose(act(batch.context), act(batch.context * 3))) == uses, name


def test_unused_inputs_start_at_zero_and_used_ones_at_the_true_fan_in():
    # input layout: obs (3), context (1), latent (2)
    for name, used in (("hidden", [0, 1, 2]), ("explicit", [0, 1, 2, 3]), ("jcpl", [0, 1, 2, 4, 5])):
        kernel = agent_lib.init(AGENT, jax.random.PRNGKey(0), _method(name)).params.actor["params"]["MLP_0"]["Dense_0"]["kernel"]
        rows = np.abs(np.asarray(kernel)).max(1)
        unused = np.setdiff1d(np.arange(6), used)
        assert np.all(rows[unused] == 0) and np.all(rows[used] > 0), name
        bound = 1 / np.sqrt(len(used))  # PyTorch's U(+-1/sqrt(fan_in)) for the method's own input width
        assert bound * 0.9 < np.abs(np.asarray(kernel)).max() <= bound, name


SAC = {"actor", "critic", "critic_target", "log_alpha"}


@pytest.mark.parametrize("name, options, moving", [
    ("hidden", {}, SAC),
    ("jcpl", {}, SAC | {"encoder"}),
    ("predictive", {}, SAC),  # two-phase: psi and D were fitted in the warm-up and stay frozen
    ("predictive", {"predictive_variant": "concurrent"}, SAC | {"encoder", "predictor"}),
    ("predictive", {"predictive_variant": "code"}, SAC | {"predictor"}),  # psi stays random
], ids=["hidden", "jcpl", "predictive-two-phase", "predictive-concurrent", "predictive-code"])
def test_update_moves_only_what_the_method_trains(name, options, moving):
    method = _method(name, **options)  # traced flags: the shared program of a mixed sweep
    state = agent_lib.init(AGENT, jax.random.PRNGKey(0), method)
    update = jax.jit(agent_lib.make_update(AGENT))
    new = state
    for i in range(4):
        batch, lists, valid = _data(jax.random.PRNGKey(10 + i))
        new, metrics = update(new, batch, lists, valid, method, jax.random.PRNGKey(i), i % 2 == 1)
    assert float(metrics.actor_steps) == AGENT.sac.policy_frequency
    for field in ("actor", "critic", "critic_target", "encoder", "predictor", "log_alpha"):
        before, after = getattr(state.params, field), getattr(new.params, field)
        same = all(np.array_equal(a, b) for a, b in zip(jax.tree.leaves(before), jax.tree.leaves(after)))
        assert same != (field in moving), f"{name}: {field} {'moved' if not same else 'did not move'}"


@pytest.mark.parametrize("name, encodings", [("hidden", 0), ("jcpl", 1)])  # jcpl (critic): the critic loss's only
def test_a_specialised_method_encodes_only_where_it_must_with_actor_steps_in_a_cond(name, encodings, monkeypatch):
    """With the actor steps behind a `lax.cond` (a traced `actor_step`), a specialised method's
    flags stay static inside the branch: hidden never runs the encoder, jcpl's actor steps reuse the
    critic loss's latent."""
    from jcpl_jax.algorithm import networks

    calls = []
    latent = networks.ContextEncoder.latent
    monkeypatch.setattr(networks.ContextEncoder, "latent", lambda *a, **k: calls.append(1) or latent(*a, **k))
    state = agent_lib.init(AGENT, jax.random.PRNGKey(0), _method(name))
    method = methods.specialise(_method(name))
    batch, lists, valid = _data(jax.random.PRNGKey(1))
    update = agent_lib.make_update(AGENT)
    jax.jit(lambda st, k, a: update(st, batch, lists, valid, method, k, a)).lower(
        state, jax.random.PRNGKey(2), jnp.bool_(True))
    assert len(calls) == encodings


def test_unused_input_weights_stay_zero_through_training():
    method = _method("hidden")
    state = agent_lib.init(AGENT, jax.random.PRNGKey(0), method)
    update = jax.jit(agent_lib.make_update(AGENT))
    for i in range(4):
        batch, lists, valid = _data(jax.random.PRNGKey(10 + i))
        state, _ = update(state, batch, lists, valid, method, jax.random.PRNGKey(i), True)
    kernel = np.asarray(state.params.critic["params"]["VmapMLP_0"]["Dense_0"]["kernel"])  # (2, in, out)
    assert np.all(kernel[:, 3:6] == 0) and np.all(kernel[:, 6] != 0)  # context+latent rows; action row


def test_log_pi_is_in_the_envs_action_units():
    """Pendulum's torque is 2a: log pi lies log 2 per dimension below the unit box's (CleanRL's
    convention); the other envs act in [-1, 1] and keep the unit box's log pi."""
    import dataclasses
    import math

    import gymnasium

    from jcpl_jax import envs

    pendulum = envs.make("pendulum")
    assert pendulum.action_scale == float(gymnasium.make("Pendulum-v1").action_space.high[0]) == 2.0
    assert envs.make("mountaincar").action_scale == float(
        gymnasium.make("MountainCarContinuous-v0").action_space.high[0]) == 1.0
    assert envs.make("cartpole").action_scale == 1.0  # CARL's continuous cart-pole: a in [-1, 1]
    assert envs.make("ant").action_scale == 1.0  # brax's ctrl range
    unit = agent_lib.AgentDef.for_env(envs.make("cartpole"), AGENT.sac, AGENT.encoder_cfg)
    scaled = dataclasses.replace(unit, action_scale=pendulum.action_scale)
    actor = unit.actor.init(jax.random.PRNGKey(0), jnp.zeros((1, unit.input_size)))
    s = jax.random.normal(jax.random.PRNGKey(1), (64, unit.input_size))
    a_unit, logp_unit = unit.policy(actor, s, jax.random.PRNGKey(2))
    a_env, logp_env = scaled.policy(actor, s, jax.random.PRNGKey(2))
    np.testing.assert_array_equal(a_unit, a_env)  # the same sample in [-1, 1]
    np.testing.assert_allclose(logp_env - logp_unit, -math.log(2.0), rtol=0, atol=2e-6)
    np.testing.assert_array_equal(logp_unit, agent_lib.networks.sample_action(
        *unit.actor.apply(actor, s), jax.random.PRNGKey(2))[1])  # scale 1: exactly the unit box
