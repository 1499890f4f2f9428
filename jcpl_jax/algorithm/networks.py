"""Flax modules: Actor, DoubleCritic, ContextEncoder (with its optional InputNorm), DynamicsPredictor.

Kernels start as PyTorch's `nn.Linear` does (the authors' code and CleanRL are PyTorch):
U(-1/sqrt(fan_in), 1/sqrt(fan_in)), i.e. variance scaling 1/3, fan-in, uniform. Biases start at 0.
"""

from __future__ import annotations

import math
from typing import Sequence

import flax.linen as nn
import jax
import jax.numpy as jnp

torch_like_kernel = nn.initializers.variance_scaling(1.0 / 3.0, "fan_in", "uniform")


class MLP(nn.Module):
    """ReLU MLP: hidden layers `hidden_sizes`, then a linear layer of `out_size`."""

    hidden_sizes: Sequence[int]
    out_size: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for width in self.hidden_sizes:
            x = nn.relu(nn.Dense(width, kernel_init=torch_like_kernel)(x))
        return nn.Dense(self.out_size, kernel_init=torch_like_kernel)(x)


class Actor(nn.Module):
    """Tanh-squashed Gaussian policy; returns (mean, log_std) of the pre-tanh Gaussian.

    log_std is squashed into [log_std_min, log_std_max] by tanh, as CleanRL does.
    """

    hidden_sizes: Sequence[int]
    action_size: int
    log_std_min: float = -5.0
    log_std_max: float = 2.0

    @nn.compact
    def __call__(self, x: jax.Array) -> tuple[jax.Array, jax.Array]:
        h = MLP(self.hidden_sizes[:-1], self.hidden_sizes[-1])(x)
        h = nn.relu(h)
        mean = nn.Dense(self.action_size, kernel_init=torch_like_kernel)(h)
        log_std = jnp.tanh(nn.Dense(self.action_size, kernel_init=torch_like_kernel)(h))
        log_std = self.log_std_min + 0.5 * (self.log_std_max - self.log_std_min) * (log_std + 1)
        return mean, log_std


def sample_action(mean: jax.Array, log_std: jax.Array, key: jax.Array,
                  action_scale: float = 1.0) -> tuple[jax.Array, jax.Array]:
    """Reparameterised tanh-Gaussian sample in [-1, 1] and its log-probability (summed over |A|)
    in the env's action units.

    The env applies action_scale * a (the pendulum's torque is 2a), so the density of the applied
    action is that of a divided by action_scale per dimension, as CleanRL (the authors' code) has it:
    log pi = log N(x; mean, std) - sum log(1 - tanh(x)^2 + 1e-6) - |A| log(action_scale).
    (CleanRL writes log(action_scale (1 - tanh(x)^2) + 1e-6): the same up to where the 1e-6 sits.)
    """
    std = jnp.exp(log_std)
    noise = jax.random.normal(key, mean.shape)
    x = mean + std * noise
    action = jnp.tanh(x)
    log_normal = -0.5 * noise**2 - log_std - 0.5 * jnp.log(2 * jnp.pi)
    log_prob = jnp.sum(log_normal - jnp.log(1 - action**2 + 1e-6), axis=-1)
    if action_scale != 1.0:
        log_prob = log_prob - mean.shape[-1] * math.log(action_scale)
    return action, log_prob


class DoubleCritic(nn.Module):
    """Twin Q networks as one vmapped module: Q(s, a) of shape (2, ...)."""

    hidden_sizes: Sequence[int]

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array) -> jax.Array:
        twin = nn.vmap(
            MLP, variable_axes={"params": 0}, split_rngs={"params": True},
            in_axes=None, out_axes=0, axis_size=2,
        )
        return twin(self.hidden_sizes, 1)(jnp.concatenate([obs, action], -1))[..., 0]


class SmallDense(nn.Dense):
    """`nn.Dense` (same parameters, names and initialisation) over inputs given in parts, as the
    layer of their concatenation (never formed); a layer of at most `FUSED` in x out weights is a
    broadcast multiply and a sum instead of a matrix product.

    Why: the encoder's layers (Pendulum 7 x 8, 8 x 4, 4 x 2) on a GPU are each a GEMM launch per
    pass, and an update is launch-bound; as multiply-sums XLA fuses them with their bias, ReLU and
    input gather (the deviceless H100 HLO of jcpl's learning loop, Pendulum, S = 10: 134.2 -> 126.6
    fused kernels per update). Wider layers keep the GEMM: the multiply-sum
    would form (rows, in, out) products.
    """

    FUSED = 1024

    @nn.compact
    def __call__(self, *parts: jax.Array) -> jax.Array:
        """parts (..., in_i) -> (..., features)."""
        widths = [x.shape[-1] for x in parts]
        kernel = self.param("kernel", self.kernel_init, (sum(widths), self.features), self.param_dtype)
        bias = self.param("bias", self.bias_init, (self.features,), self.param_dtype)
        if sum(widths) * self.features > self.FUSED:
            return jnp.concatenate(parts, -1) @ kernel + bias
        y, at = bias, 0
        for x, n in zip(parts, widths):
            y = y + jnp.sum(x[..., :, None] * kernel[at:at + n], -2)  # (..., n, 1) * (n, out) -> (..., out)
            at += n
        return y


class InputNorm(nn.Module):
    """(x - shift) / scale per input dimension, over inputs given in parts. shift and scale are
    parameters set from data (`fit_input_norm`), never by a gradient: they enter under
    stop_gradient, so their gradient is 0 and Adam leaves them where they are."""

    @nn.compact
    def __call__(self, *parts: jax.Array) -> tuple[jax.Array, ...]:
        widths = [x.shape[-1] for x in parts]
        shift = jax.lax.stop_gradient(self.param("shift", nn.initializers.zeros, (sum(widths),)))
        scale = jax.lax.stop_gradient(self.param("scale", nn.initializers.ones, (sum(widths),)))
        out, at = [], 0
        for x, n in zip(parts, widths):
            out.append((x - shift[at:at + n]) / scale[at:at + n])
            at += n
        return tuple(out)


def encoder_inputs(obs: jax.Array, action: jax.Array, next_obs: jax.Array, delta: bool) -> tuple[jax.Array, ...]:
    """What psi sees of transitions (..., d): (s, a, s'), or (s, a, s' - s) with `delta`."""
    return obs, action, next_obs - obs if delta else next_obs


def fit_input_norm(encoder_params: dict, inputs: jax.Array) -> dict:
    """`encoder_params` with the `InputNorm` set to standardise `inputs` (M, width). A dimension
    that barely varies (std < 1e-3) is only centred: dividing it would blow its noise up to unit scale."""
    std = jnp.std(inputs, 0)
    norm = {"shift": jnp.mean(inputs, 0), "scale": jnp.where(std < 1e-3, 1.0, std)}
    return {**encoder_params, "params": {**encoder_params["params"], "norm": norm}}


class ContextEncoder(nn.Module):
    """psi: each transition (s, a, s') -> embedding (ReLU MLP); a list's latent is the mean of its
    transitions' embeddings.

    `latent` computes that mean with the final (linear) layer applied after averaging the hidden
    features, mean_j(W f_j + b) = W mean_j(f_j) + b: the same function. Layers are `SmallDense`.
    `delta` feeds s' - s instead of s'; `normalise` standardises the input (`InputNorm`, whose
    parameters exist only then, so the paper's encoder has the paper's parameters).
    """

    hidden_sizes: Sequence[int]
    latent_size: int
    delta: bool = False
    normalise: bool = False

    def setup(self):
        self.hidden = [SmallDense(w, kernel_init=torch_like_kernel) for w in self.hidden_sizes]
        self.out = SmallDense(self.latent_size, kernel_init=torch_like_kernel)
        if self.normalise:
            self.norm = InputNorm()

    def features(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        """(..., d) transitions -> (..., hidden_sizes[-1]) last hidden features."""
        x = encoder_inputs(obs, action, next_obs, self.delta)
        if self.normalise:
            x = self.norm(*x)
        for layer in self.hidden:
            x = (nn.relu(layer(*x)),)
        return jnp.concatenate(x, -1)

    def __call__(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array) -> jax.Array:
        """Per-transition embedding (..., latent_size)."""
        return self.out(self.features(obs, action, next_obs))

    def latent(self, obs: jax.Array, action: jax.Array, next_obs: jax.Array, valid: jax.Array) -> jax.Array:
        """Lists (..., h, d), each wholly valid or not (valid: (...,) bool) -> mean embedding
        (..., latent); 0 where not valid (a context with no transitions yet) and for h = 0."""
        if obs.shape[-2] == 0:  # no mean to take (0 / 0)
            return jnp.zeros(obs.shape[:-2] + (self.latent_size,), obs.dtype)
        return self.out(jnp.mean(self.features(obs, action, next_obs), -2)) * valid[..., None]


class DynamicsPredictor(nn.Module):
    """D: (s, a, latent) -> predicted s' (predictive identification, Evans et al. 2022)."""

    hidden_sizes: Sequence[int]
    obs_size: int

    @nn.compact
    def __call__(self, obs: jax.Array, action: jax.Array, latent: jax.Array) -> jax.Array:
        return MLP(self.hidden_sizes, self.obs_size)(jnp.concatenate([obs, action, latent], -1))
