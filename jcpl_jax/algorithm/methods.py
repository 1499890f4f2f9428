"""The paper's methods as data: what the policy sees and which losses reach the context encoder.

| method       | policy/critic input                  | encoder trained by                                     |
| ------------ | ------------------------------------ | ------------------------------------------------------ |
| `hidden`     | obs                                  | - (domain randomisation; lower bound)                  |
| `explicit`   | obs + true context value             | - (upper bound)                                        |
| `predictive` | obs + stop_gradient(latent)          | next-state prediction loss of D(s, a, latent) -> s',   |
|              |                                      | fitted before learning, then frozen (two-phase)        |
| `jcpl`       | obs + latent                         | the RL losses: the critic's (`--encoder-grad`)         |
| `default`    | obs                                  | - (trained on the default context only; a reference)   |

A `Method` is a pytree of 0/1 floats, not a class: one update function serves every method, and a
sweep can vmap over methods as it does over seeds. All networks have the same input layout,
`obs + [context feature] + [latent]`; a method that does not use a part feeds zeros there, whose
weights get zero gradient and never move (and are initialised to zero, see `agent.init`).

Options where the paper and the authors' code disagree (PAPER.md):
- `encoder_grad`: `critic` (the authors' code, which made the paper's numbers: the default),
  `both` (Algorithm 1), `actor` (prose), or `policy`: the critic loss, plus the actor loss
  through the *policy's* copy of the latent only. In `both` and `actor` the actor loss -Q(s + l, pi(s + l)) also reaches psi through the
  critic's input l, so minimising it can move l to where Q overestimates (RESULTS.md, finding 2);
  `policy` detaches the critic's copy;
- `predictive_variant`: `two-phase` (the paper's section 3.1 and Figure 2: psi and D are fitted
  on the warm-up transitions for `identification_steps` gradient steps inside the compiled
  warm-up, then frozen while the policy learns), `concurrent` (the prediction loss trains psi
  and D alongside the policy, every update) or `code` (the authors' code: D is trained but the
  latent is computed under no_grad, so the encoder stays at its random initialisation);
- `explicit_context`: `raw` (paper) or `normalised` (context / default).
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from jcpl_jax.config import ENCODER_GRADS, EXPLICIT_CONTEXTS, PREDICTIVE_VARIANTS
from jcpl_jax.contexts import ContextSet

METHODS = ("hidden", "explicit", "predictive", "jcpl", "default")

# A *label* names a method and, optionally, one option: "jcpl-critic" is jcpl with
# encoder_grad=critic. A bare name takes the options of the run's config. Labels let one sweep
# hold the paper's methods and their ablations side by side.
VARIANTS = {
    "jcpl-both": ("jcpl", "encoder_grad", "both"),
    "jcpl-critic": ("jcpl", "encoder_grad", "critic"),
    "jcpl-actor": ("jcpl", "encoder_grad", "actor"),
    "jcpl-policy": ("jcpl", "encoder_grad", "policy"),
    "predictive-two-phase": ("predictive", "predictive_variant", "two-phase"),
    "predictive-concurrent": ("predictive", "predictive_variant", "concurrent"),
    "predictive-code": ("predictive", "predictive_variant", "code"),
    "explicit-raw": ("explicit", "explicit_context", "raw"),
    "explicit-normalised": ("explicit", "explicit_context", "normalised"),
}
LABELS = METHODS + tuple(VARIANTS)
# `reproduce --ablations`: an option -> the variant labels trained beside the paper's methods
ABLATIONS = {
    "encoder-grad": ("jcpl-both", "jcpl-actor", "jcpl-policy"),
    "predictive-variant": ("predictive-concurrent", "predictive-code"),
    "explicit-context": ("explicit-normalised",),
}


def parse_label(label: str, **options: str) -> tuple[str, dict[str, str]]:
    """(method name, options) of a label; `options` are the defaults a variant overrides."""
    if label in METHODS:
        return label, options
    if label in VARIANTS:
        name, option, value = VARIANTS[label]
        return name, {**options, option: value}
    raise ValueError(f"unknown method {label!r}; valid methods: {', '.join(LABELS)}")


@struct.dataclass
class Method:
    """One run's method, as () float32 flags (1 on, 0 off), or Python floats (`specialise`)."""

    use_context: jax.Array  # policy/critic input includes the context value (explicit)
    context_scale: jax.Array  # multiplies that value: 1 (raw) or 1 / default (normalised); (d,) for d features
    use_latent: jax.Array  # policy/critic input includes the latent (predictive, jcpl)
    critic_trains_encoder: jax.Array  # critic loss reaches the encoder
    actor_trains_encoder: jax.Array  # actor loss reaches the encoder
    actor_through_critic: jax.Array  # ... also through the critic's copy of the latent (not `policy`)
    train_predictor: jax.Array  # the dynamics predictor is trained while the policy learns
    predictor_trains_encoder: jax.Array  # ... and that prediction loss reaches the encoder
    identify_first: jax.Array  # psi and D are fitted in the warm-up, then frozen (two-phase)


def make_method(
    name: str,
    contexts: ContextSet,
    encoder_grad: str = "critic",
    predictive_variant: str = "two-phase",
    explicit_context: str = "raw",
) -> Method:
    """The flags of method `name`; unknown names or options raise ValueError listing the valid ones."""
    if name not in METHODS:
        raise ValueError(f"unknown method {name!r}; valid methods: {', '.join(METHODS)}")
    for option, value, valid in (
        ("encoder_grad", encoder_grad, ENCODER_GRADS),
        ("predictive_variant", predictive_variant, PREDICTIVE_VARIANTS),
        ("explicit_context", explicit_context, EXPLICIT_CONTEXTS),
    ):
        if value not in valid:
            raise ValueError(f"unknown {option} {value!r}; valid: {', '.join(valid)}")
    jcpl = name == "jcpl"
    predictive = name == "predictive"
    default = np.asarray(contexts.default, np.float64)  # () or (d,): one scale per context feature
    flags = dict(
        use_context=name == "explicit",
        context_scale=1.0 / default if explicit_context == "normalised" else np.ones_like(default),
        use_latent=jcpl or predictive,
        critic_trains_encoder=jcpl and encoder_grad in ("both", "critic", "policy"),
        actor_trains_encoder=jcpl and encoder_grad in ("both", "actor", "policy"),
        actor_through_critic=jcpl and encoder_grad in ("both", "actor"),
        train_predictor=predictive and predictive_variant in ("concurrent", "code"),
        predictor_trains_encoder=predictive and predictive_variant == "concurrent",
        identify_first=predictive and predictive_variant == "two-phase",
    )
    return Method(**{k: jnp.asarray(v, jnp.float32) for k, v in flags.items()})


def train_contexts(name: str, contexts: ContextSet) -> np.ndarray:
    """(K,) or (K, d) context of each training partition: C_train, or the default |C_train| times
    for `default`.

    `default` keeps K partitions (and so the same env instances and budget as every other
    method), all at the default context.
    """
    k = len(contexts.train)
    if name == "default":
        return np.array(np.broadcast_to(np.asarray(contexts.default, np.float32), (k,) + contexts.shape))
    return np.asarray(contexts.train, np.float32)


def stack(methods: list[Method]) -> Method:
    """Stacks methods along a new leading axis (one per run of a sweep)."""
    return jax.tree.map(lambda *xs: jnp.stack(xs), *methods)


def specialise(method: Method) -> Method:
    """The same method with Python floats as flags, for a program that serves this method alone.

    Traced flags let one program serve every method (a multi-method sweep); static flags let
    tracing drop what the method never uses (the encoder of `hidden`, the predictor of `jcpl`).
    """
    return jax.tree.map(lambda x: float(x) if np.ndim(x) == 0 else np.asarray(x, np.float32), method)


# ---- flags, static or traced: the one place that tells them apart -----------------------------
# A flag is a Python float in a specialised method (known when tracing: what it turns off is not
# computed) and a () float32 array in a traced one (one program for every method). The three
# operations below give both the same values; nothing else in the package looks at a flag's type.

def _static(flag) -> float | None:
    return flag if isinstance(flag, float) else None


def is_off(flag) -> bool:
    """True when `flag` is statically 0 (a specialised method), so its work can be skipped."""
    return _static(flag) == 0.0


def select(flag, on: jax.Array, off: jax.Array) -> jax.Array:
    """`on` where `flag` is 1, `off` where it is 0, as arithmetic: flag * on + (1 - flag) * off
    (exact for flag in {0, 1}; the gradient reaches each side only where its weight is 1)."""
    static = _static(flag)
    if static is not None:
        return on if static else off
    return flag * on + (1.0 - flag) * off


def choose(flag, on, off):
    """The pytree `on` where `flag` is 1, else `off` (a select, for optimiser states and parameters)."""
    static = _static(flag)
    if static is not None:
        return on if static else off
    return jax.tree.map(lambda a, b: jnp.where(flag > 0, a, b), on, off)


def gate(x: jax.Array, flag) -> jax.Array:
    """`x` in value; its gradient is passed through only where `flag` is 1."""
    return select(flag, x, jax.lax.stop_gradient(x))
