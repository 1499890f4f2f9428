"""SAC with a context encoder: the agent's state, its losses, and one update for every method.

Names follow PAPER.md: a *context list* is h transitions (s, a, s') of one context, the *latent*
l = psi(list) the mean of their embeddings, the *augmented state* s + [c] + [l] (see `methods`).

One gradient update (CleanRL's order, Algorithm 1 of the paper):
1. critic: y = r + gamma (1 - terminated) (min_i Qtarget_i(s' + l, a') - alpha log pi(a'|s' + l)),
   a' ~ pi(s' + l) with l detached on the s' side; loss sum_i mean (Q_i(s + l, a) - y)^2;
2. predictor (predictive, `concurrent` and `code`): mean (D(s, a, l) - s')^2; in the paper's
   `two-phase` variant psi and D are instead fitted on the warm-up transitions (`make_identify`,
   called by the compiled warm-up) and stay frozen in every update;
3. on every `policy_frequency`-th update, `policy_frequency` actor steps, each
   loss mean(alpha log pi(a|s + l) - min_i Q_i(s + l, a)), a ~ pi(s + l), followed by a
   temperature step on -(log alpha (log pi + target_entropy)), log pi from the updated actor;
   where the actor loss does not train psi, l is the critic loss's latent of this batch (the
   authors' code forms the augmented observation once per batch), else psi's current output;
4. Polyak averaging of the target critics.

The encoder psi has its own Adam (the paper's encoder optimiser, lr 1e-3). It takes a step after
each loss that may train it (critic, actor, prediction), with that loss's gradient; a method's
flags gate both the gradient (`methods.gate`) and the step itself, so a loss that must not train
psi neither moves it nor touches its optimiser state. The temperature step uses the latent of the
actor step it follows (a constant, as in CleanRL, where the augmented observation is fixed per batch).

log pi is in the env's action units (`AgentDef.action_scale`, CleanRL's convention): for the
pendulum, whose torque is 2a, it is log 2 lower than the unit box's, which shifts both the soft
value and what the temperature's target -|A| means.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from jcpl_jax.config import EncoderConfig, SACConfig
from jcpl_jax.algorithm import networks
from jcpl_jax.algorithm.buffer import Transition
from jcpl_jax.algorithm.methods import choose, gate, is_off, Method, select


@struct.dataclass
class AgentParams:
    actor: dict
    critic: dict  # twin critics, leading axis 2
    critic_target: dict
    encoder: dict  # psi
    predictor: dict  # D
    log_alpha: jax.Array  # () entropy temperature, log scale


@struct.dataclass
class AgentOptState:
    actor: optax.OptState
    critic: optax.OptState
    alpha: optax.OptState
    predictor: optax.OptState
    encoder: optax.OptState


@struct.dataclass
class AgentState:
    params: AgentParams
    opt_state: AgentOptState


@dataclasses.dataclass(frozen=True)
class AgentDef:
    """The static half of the agent: modules, optimisers, sizes."""

    obs_size: int
    action_size: int
    sac: SACConfig
    encoder_cfg: EncoderConfig
    action_scale: float = 1.0  # the env applies action_scale * a; log pi is in those units
    context_size: int = 1  # the context's slot in the input: 1 for a () context, d for a (d,) one

    @classmethod
    def for_env(cls, env, sac: SACConfig, encoder_cfg: EncoderConfig) -> "AgentDef":
        return cls(env.observation_size, env.action_size, sac, encoder_cfg, env.action_scale,
                   max(1, env.contexts.dim))

    @property
    def input_size(self) -> int:
        """Augmented state: obs + context features (1 or d) + latent."""
        return self.obs_size + self.context_size + self.encoder_cfg.latent_size

    @property
    def target_entropy(self) -> float:
        t = self.sac.target_entropy
        return -float(self.action_size) if math.isnan(t) else t

    @property
    def actor(self) -> networks.Actor:
        return networks.Actor(self.sac.hidden_sizes, self.action_size, self.sac.log_std_min, self.sac.log_std_max)

    @property
    def critic(self) -> networks.DoubleCritic:
        return networks.DoubleCritic(self.sac.hidden_sizes)

    @property
    def encoder(self) -> networks.ContextEncoder:
        enc = self.encoder_cfg
        return networks.ContextEncoder(enc.encoder_hidden_sizes, enc.latent_size, delta=enc.encoder_input == "delta",
                                       normalise=enc.encoder_norm == "warmup")

    def fit_encoder_norm(self, encoder_params: dict, data: Transition) -> dict:
        """psi's `InputNorm` (`--encoder-norm warmup`) fitted to transitions `data` (fields (M, ...))."""
        inputs = networks.encoder_inputs(data.obs, data.action, data.next_obs, self.encoder.delta)
        return networks.fit_input_norm(encoder_params, jnp.concatenate(inputs, -1))

    @property
    def predictor(self) -> networks.DynamicsPredictor:
        return networks.DynamicsPredictor(self.encoder_cfg.predictor_hidden_sizes, self.obs_size)

    def optimisers(self) -> dict[str, optax.GradientTransformation]:
        enc = optax.adam(self.encoder_cfg.encoder_lr)
        return dict(actor=optax.adam(self.sac.actor_lr), critic=optax.adam(self.sac.critic_lr),
                    alpha=optax.adam(self.sac.alpha_lr), predictor=enc, encoder=enc)

    # ---- the augmented state -----------------------------------------------------------------

    def augment(self, obs: jax.Array, context: jax.Array, latent: jax.Array, method: Method) -> jax.Array:
        """(..., obs) + (...,) or (..., d) + (..., latent) -> (..., input_size); unused parts are zeros."""
        slot = context[..., None] if self.context_size == 1 else context  # (..., 1 or d)
        feature = method.use_context * method.context_scale * slot
        return jnp.concatenate([obs, feature, method.use_latent * latent], -1)

    def input_mask(self, method: Method) -> jax.Array:
        """(input_size,) 1 where the method feeds something, 0 where it feeds zeros."""
        return jnp.concatenate([
            jnp.ones((self.obs_size,)), jnp.broadcast_to(method.use_context, (self.context_size,)),
            jnp.broadcast_to(method.use_latent, (self.encoder_cfg.latent_size,))])

    def latent(self, encoder_params, lists: Transition, valid: jax.Array) -> jax.Array:
        """Context lists (..., h) -> latent (..., latent_size); 0 where `valid` is False."""
        return self.encoder.apply(encoder_params, lists.obs, lists.action, lists.next_obs, valid,
                                  method=networks.ContextEncoder.latent)

    def latent_for(self, encoder_params, lists: Transition, valid: jax.Array, method: Method) -> jax.Array:
        """The latent the policy sees: skipped (zeros) when a specialised method uses none."""
        if is_off(method.use_latent):
            return jnp.zeros(valid.shape + (self.encoder_cfg.latent_size,))
        return self.latent(encoder_params, lists, valid)

    def policy(self, actor_params, s: jax.Array, key) -> tuple[jax.Array, jax.Array]:
        """(action in [-1, 1], log pi in the env's action units) ~ pi(. | s) for augmented states s."""
        mean, log_std = self.actor.apply(actor_params, s)
        return networks.sample_action(mean, log_std, key, self.action_scale)

    def act(self, params: AgentParams, obs, context, lists, valid, method: Method, key) -> jax.Array:
        """A sampled action in [-1, 1] for s + [c] + [psi(lists)]."""
        latent = self.latent_for(params.encoder, lists, valid, method)
        return self.policy(params.actor, self.augment(obs, context, latent, method), key)[0]


def _fit_first_layer(params: dict, mlp: str, mask: jax.Array) -> dict:
    """Zeroes the first layer's rows of unused inputs and rescales the others to the true fan-in.

    Kernels are initialised U(+-1/sqrt(fan_in)) over the full input width; a method that uses
    only `mask.sum()` of the inputs gets the bound its own smaller network would have.
    """
    layer = params["params"][mlp]["Dense_0"]
    kernel = layer["kernel"] * mask[:, None] * jnp.sqrt(mask.size / jnp.sum(mask))  # (..., in, out)
    mlp_params = {**params["params"][mlp], "Dense_0": {**layer, "kernel": kernel}}
    return {**params, "params": {**params["params"], mlp: mlp_params}}


def init(agent: AgentDef, key: jax.Array, method: Method) -> AgentState:
    """Fresh parameters and optimiser states for one run of `method`."""
    k_actor, k_critic, k_encoder, k_predictor = jax.random.split(key, 4)
    x = jnp.zeros((1, agent.input_size))
    a = jnp.zeros((1, agent.action_size))
    o = jnp.zeros((1, agent.obs_size))
    l = jnp.zeros((1, agent.encoder_cfg.latent_size))
    mask = agent.input_mask(method)
    actor = _fit_first_layer(agent.actor.init(k_actor, x), "MLP_0", mask)
    critic = _fit_first_layer(agent.critic.init(k_critic, x, a), "VmapMLP_0",
                              jnp.concatenate([mask, jnp.ones((agent.action_size,))]))
    params = AgentParams(
        actor=actor, critic=critic, critic_target=critic,
        encoder=agent.encoder.init(k_encoder, o, a, o),
        predictor=agent.predictor.init(k_predictor, o, a, l),
        log_alpha=jnp.zeros((), jnp.float32),
    )
    opts = agent.optimisers()
    targets = dict(actor=params.actor, critic=params.critic, alpha=params.log_alpha,
                   predictor=params.predictor, encoder=params.encoder)
    return AgentState(params=params, opt_state=AgentOptState(**{k: opts[k].init(v) for k, v in targets.items()}))


class Losses(NamedTuple):
    critic: Callable
    actor: Callable
    alpha: Callable
    predictor: Callable


def make_losses(agent: AgentDef) -> Losses:
    """Pure loss functions of the paper's quantities; see the module docstring for the equations.

    `latent=None` means "compute the latent of `lists` here, with gradient to the encoder where
    the method lets this loss train it"; a given latent is used as a constant.
    """
    gamma = agent.sac.gamma

    def critic_loss(critic_params, encoder_params, params: AgentParams, batch: Transition,
                    lists: Transition, valid, method: Method, key):
        latent = agent.latent_for(encoder_params, lists, valid, method)  # (B, latent)
        s = agent.augment(batch.obs, batch.context, gate(latent, method.critic_trains_encoder), method)
        s_next = agent.augment(batch.next_obs, batch.context, jax.lax.stop_gradient(latent), method)
        a_next, logp_next = agent.policy(params.actor, s_next, key)
        alpha = jnp.exp(params.log_alpha)
        q_next = jnp.min(agent.critic.apply(params.critic_target, s_next, a_next), 0) - alpha * logp_next
        target_q = jax.lax.stop_gradient(batch.reward + gamma * (1.0 - batch.terminated) * q_next)
        q = agent.critic.apply(critic_params, s, batch.action)  # (2, B)
        loss = jnp.sum(jnp.mean((q - target_q) ** 2, -1))
        return loss, (jnp.mean(q), jax.lax.stop_gradient(latent))

    def actor_loss(actor_params, encoder_params, params: AgentParams, batch: Transition,
                   lists: Transition, valid, method: Method, key, latent=None, shared=None):
        """`latent` given: used as a constant. Else computed here from the current encoder where the
        actor loss trains it; where it does not, runs of a traced program take `shared` (the critic
        loss's latent), as a specialised program does (see `make_update`)."""
        if latent is None:
            fresh = agent.latent_for(encoder_params, lists, valid, method)
            constant = jax.lax.stop_gradient(fresh if shared is None else shared)
            latent = select(method.actor_trains_encoder, fresh, constant)
        s = agent.augment(batch.obs, batch.context, latent, method)
        action, logp = agent.policy(actor_params, s, key)
        # the critic's copy of the latent passes the actor loss's gradient only where the method says
        s_q = agent.augment(batch.obs, batch.context, gate(latent, method.actor_through_critic), method)
        q = jnp.min(agent.critic.apply(params.critic, s_q, action), 0)
        return jnp.mean(jnp.exp(params.log_alpha) * logp - q), jax.lax.stop_gradient(latent)

    def alpha_loss(log_alpha, log_prob):
        return -jnp.mean(jnp.exp(log_alpha) * jax.lax.stop_gradient(log_prob + agent.target_entropy))

    def predictor_loss(predictor_params, encoder_params, batch: Transition, lists: Transition,
                       valid, trains_encoder):
        """Next-state MSE of D(s, a, l); `trains_encoder` (a method flag) gates its gradient to psi."""
        latent = gate(agent.latent(encoder_params, lists, valid), trains_encoder)
        predicted = agent.predictor.apply(predictor_params, batch.obs, batch.action, latent)
        return jnp.mean((predicted - batch.next_obs) ** 2)

    return Losses(critic_loss, actor_loss, alpha_loss, predictor_loss)


class UpdateMetrics(NamedTuple):
    critic_loss: jax.Array
    q: jax.Array
    predictor_loss: jax.Array
    actor_loss: jax.Array  # mean over this update's actor steps; 0 if none
    alpha_loss: jax.Array
    alpha: jax.Array
    entropy: jax.Array  # -mean log pi of the batch, from the last actor step
    actor_steps: jax.Array  # actor steps taken in this update (0 or policy_frequency)


def _step(opts, name, opt_state: AgentOptState, params, grads):
    """One optimiser step of `name` ("actor", "critic", ...) -> (params, opt_state)."""
    updates, new_state = opts[name].update(grads, getattr(opt_state, name), params)
    return optax.apply_updates(params, updates), opt_state.replace(**{name: new_state})


def _gated_step(opts, name, flag, opt_state: AgentOptState, params, grads):
    """An optimiser step that happens only where `flag` is 1 (skipped if statically 0)."""
    if is_off(flag):
        return params, opt_state
    return choose(flag, _step(opts, name, opt_state, params, grads), (params, opt_state))


def make_identify(agent: AgentDef) -> Callable:
    """`identify(state, batch, lists, valid, method) -> (state, prediction loss)`: one gradient step
    of the two-phase predictive fit (psi and D on the prediction loss), where `method.identify_first`."""
    loss_fn = make_losses(agent).predictor
    opts = agent.optimisers()

    def identify(state: AgentState, batch: Transition, lists: Transition, valid, method: Method):
        params, opt_state = state.params, state.opt_state
        loss, (g_pred, g_enc) = jax.value_and_grad(loss_fn, (0, 1))(
            params.predictor, params.encoder, batch, lists, valid, method.identify_first)
        predictor, opt_state = _gated_step(opts, "predictor", method.identify_first, opt_state,
                                           params.predictor, g_pred)
        encoder, opt_state = _gated_step(opts, "encoder", method.identify_first, opt_state, params.encoder, g_enc)
        return AgentState(params.replace(predictor=predictor, encoder=encoder), opt_state), loss

    return identify


def make_update(agent: AgentDef) -> Callable:
    """`update(state, batch, lists, valid, method, key, actor_step) -> (state, UpdateMetrics)`.

    `actor_step` depends only on the update counter: a Python bool where that is known when
    tracing (`programs.Trainer` lays updates out that way where it can; then nothing branches at
    run time), else an unbatched traced bool, so that the `lax.cond` below stays a real branch under
    vmap instead of computing both sides. With a specialised method (`methods.specialise`) the
    steps a method never needs are not traced.
    """
    losses = make_losses(agent)
    opts = agent.optimisers()
    freq = agent.sac.policy_frequency
    step = functools.partial(_step, opts)
    gated_step = functools.partial(_gated_step, opts)

    def actor_steps(method: Method, state: AgentState, batch, lists, valid, key, shared):
        # When the actor loss cannot train the encoder, every actor step acts on the latent the
        # critic loss computed (before this update's encoder steps): the authors' code forms the
        # augmented observation once per batch, and the encoder runs once instead of three times.
        fixed = shared if is_off(method.actor_trains_encoder) else None

        def one(state: AgentState, key):
            params, opt_state = state.params, state.opt_state
            k_pi, k_alpha = jax.random.split(key)
            (loss, latent), (g_actor, g_enc) = jax.value_and_grad(losses.actor, (0, 1), has_aux=True)(
                params.actor, params.encoder, params, batch, lists, valid, method, k_pi, fixed, shared)
            actor, opt_state = step("actor", opt_state, params.actor, g_actor)
            encoder, opt_state = gated_step("encoder", method.actor_trains_encoder, opt_state, params.encoder, g_enc)
            params = params.replace(actor=actor, encoder=encoder)
            # temperature, with log pi of the updated actor on the same augmented states (CleanRL)
            s = agent.augment(batch.obs, batch.context, latent, method)
            _, logp = agent.policy(params.actor, s, k_alpha)
            a_loss, g_alpha = jax.value_and_grad(losses.alpha)(params.log_alpha, logp)
            log_alpha, opt_state = step("alpha", opt_state, params.log_alpha, g_alpha)
            params = params.replace(log_alpha=log_alpha)
            return AgentState(params, opt_state), (loss, a_loss, -jnp.mean(logp))

        state, (actor_l, alpha_l, entropy) = jax.lax.scan(one, state, jax.random.split(key, freq))
        return state, (jnp.mean(actor_l), jnp.mean(alpha_l), entropy[-1], jnp.float32(freq))

    def no_actor_steps(method: Method, state: AgentState, *_):
        zero = jnp.zeros(())
        return state, (zero, zero, zero, zero)

    def update(state: AgentState, batch: Transition, lists: Transition, valid, method: Method, key,
               actor_step):
        k_critic, k_actor = jax.random.split(key)
        params, opt_state = state.params, state.opt_state
        (c_loss, (q, shared)), (g_critic, g_enc) = jax.value_and_grad(losses.critic, (0, 1), has_aux=True)(
            params.critic, params.encoder, params, batch, lists, valid, method, k_critic)
        critic, opt_state = step("critic", opt_state, params.critic, g_critic)
        encoder, opt_state = gated_step("encoder", method.critic_trains_encoder, opt_state, params.encoder, g_enc)
        params = params.replace(critic=critic, encoder=encoder)

        p_loss = jnp.zeros(())
        if not is_off(method.train_predictor):
            p_loss, (g_pred, g_enc) = jax.value_and_grad(losses.predictor, (0, 1))(
                params.predictor, params.encoder, batch, lists, valid, method.predictor_trains_encoder)
            p_loss = method.train_predictor * p_loss  # 0 for the methods that train no predictor
            predictor, opt_state = gated_step("predictor", method.train_predictor, opt_state,
                                              params.predictor, g_pred)
            encoder, opt_state = gated_step("encoder", method.predictor_trains_encoder, opt_state,
                                            params.encoder, g_enc)
            params = params.replace(predictor=predictor, encoder=encoder)

        # the method is bound, not an operand: a cond's operands become traced values in its
        # branches, which would turn a specialised method's static flags into data and trace the
        # steps it never needs (the encoder in every actor step of hidden and jcpl)
        without, with_ = (functools.partial(f, method) for f in (no_actor_steps, actor_steps))
        operands = (AgentState(params, opt_state), batch, lists, valid, k_actor, shared)
        if isinstance(actor_step, bool):
            state, (a_loss, alpha_loss, entropy, n_actor) = (with_ if actor_step else without)(*operands)
        else:
            state, (a_loss, alpha_loss, entropy, n_actor) = jax.lax.cond(actor_step, with_, without, *operands)

        params = state.params
        target = optax.incremental_update(params.critic, params.critic_target, agent.sac.tau)
        state = state.replace(params=params.replace(critic_target=target))
        metrics = UpdateMetrics(
            critic_loss=c_loss, q=q, predictor_loss=p_loss, actor_loss=a_loss, alpha_loss=alpha_loss,
            alpha=jnp.exp(state.params.log_alpha), entropy=entropy, actor_steps=n_actor)
        return state, metrics

    return update
