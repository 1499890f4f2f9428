"""Frozen configs (paper defaults) and the command line generated from their fields.

`SACConfig` is the paper's Table 3, `EncoderConfig` its context encoder, `RunConfig` one sweep
(an env, a method, S seeds). Every field carries its help text; `add_arguments` turns the fields
into argparse flags (`context_list_size` -> `--context-list-size`) and `from_arguments` back.
"""

from __future__ import annotations

import argparse
import dataclasses
import math
import typing
from typing import Any


def _field(default: Any, help: str, choices: tuple | None = None):
    meta = {"help": help}
    if choices is not None:
        meta["choices"] = choices
    return dataclasses.field(default=default, metadata=meta)


@dataclasses.dataclass(frozen=True)
class SACConfig:
    """Soft actor-critic, CleanRL's `sac_continuous_action` with the paper's Table 3."""

    gamma: float = _field(0.99, "discount factor")
    tau: float = _field(0.005, "Polyak step of the target critics, every gradient update")
    batch_size: int = _field(256, "transitions per gradient update")
    learning_starts: int = _field(5000, "random-action env steps before learning starts")
    actor_lr: float = _field(3e-4, "actor Adam learning rate")
    critic_lr: float = _field(1e-3, "critic Adam learning rate")
    alpha_lr: float = _field(1e-3, "entropy-temperature Adam learning rate")
    policy_frequency: int = _field(
        2, "actor update interval in gradient updates; on those updates the actor takes this many steps")
    hidden_sizes: tuple[int, ...] = _field((256, 256), "hidden layer widths of actor and critics")
    log_std_min: float = _field(-5.0, "lower end of the actor's squashed log-std")
    log_std_max: float = _field(2.0, "upper end of the actor's squashed log-std")
    replay_size: int = _field(1_000_000, "replay capacity (never wraps at the paper's budget)")
    target_entropy: float = _field(
        math.nan, "entropy target of the auto-tuned temperature; NaN means -|A|")


@dataclasses.dataclass(frozen=True)
class EncoderConfig:
    """The context encoder psi and the dynamics predictor D of the predictive baseline."""

    encoder_hidden_sizes: tuple[int, ...] = _field((8, 4), "hidden widths of the per-transition encoder MLP")
    latent_size: int = _field(2, "size of the latent context")
    context_list_size: int = _field(20, "h: transitions per context list (mean of their embeddings)")
    encoder_lr: float = _field(1e-3, "encoder and predictor Adam learning rate")
    predictor_hidden_sizes: tuple[int, ...] = _field((8, 4), "hidden widths of the dynamics predictor")
    identification_steps: int = _field(
        5000, "predictive two-phase: gradient steps that fit psi and D on the warm-up transitions before they "
              "are frozen (one per warm-up transition at the paper's budget)")
    encoder_input: str = _field(
        "transition", "what psi sees of a transition: transition (s, a, s'; the paper) or delta (s, a, s' - s: "
                      "the change the dynamics make, which the context scales)", ("transition", "delta"))
    encoder_norm: str = _field(
        "none", "scaling of psi's input: none (the paper) or warmup (each input dimension standardised by its "
                "mean and std over the warm-up transitions, then held fixed)", ("none", "warmup"))


ENCODER_GRADS = ("critic", "both", "actor", "policy")
PREDICTIVE_VARIANTS = ("two-phase", "concurrent", "code")
EXPLICIT_CONTEXTS = ("raw", "normalised")


@dataclasses.dataclass(frozen=True)
class RunConfig:
    """One sweep: one env, one method, `seeds` independent seeds in one compiled program."""

    env: str = _field("pendulum", "environment (see jcpl_jax.envs.REGISTRY)")
    method: str = _field("jcpl", "hidden | explicit | predictive | jcpl | default, or a variant label "
                                 "such as jcpl-critic (see jcpl_jax.methods)")
    seeds: int = _field(1, "independent seeds, vmapped into one program")
    seed: int = _field(0, "first seed; the sweep's seeds are seed, seed+1, ...")
    steps: int = _field(30_000, "total env steps per run, summed over its env instances")
    num_envs: int = _field(0, "env instances per run, a multiple of |C_train|; 0 means one per training context")
    updates_per_step: int = _field(1, "gradient updates per env step (update-to-data ratio)")
    encoder_grad: str = _field(
        "critic", "losses that train the jcpl encoder: critic (the authors' code, which made the paper's numbers; "
                  "the default because Algorithm 1's literal `both` lets the actor loss push the latent to where "
                  "the critic overestimates, and diverged on Ant in every seed of our GPU grid), both (Algorithm "
                  "1), actor (the paper's prose), policy (critic, plus the actor loss through the policy's input "
                  "only)",
        ENCODER_GRADS)
    predictive_variant: str = _field(
        "two-phase", "predictive encoder: two-phase (the paper, section 3.1: psi and D fitted on the warm-up "
                     "transitions, then frozen), concurrent (trained by the prediction loss alongside the policy) "
                     "or code (the authors' frozen random encoder)",
        PREDICTIVE_VARIANTS)
    explicit_context: str = _field(
        "raw", "context value fed to the explicit method: raw (paper) or normalised by the default",
        EXPLICIT_CONTEXTS)
    ant_mass: str = _field(
        "relative", "Ant's torso-mass context: relative (torso = c/10 x the model's own, inertia and derived "
                    "constants scaled alike: CARL's scale on today's model) or absolute (torso = c kg, CARL's "
                    "literal call, which pins today's 0.9 kg ant to the floor)", ("relative", "absolute"))
    context_features: tuple[str, ...] = _field(
        (), "the CARL context features the contexts vary (`g l` or `g,l`; see jcpl_jax.envs.features), the "
            "others at their defaults; empty means the env's paper feature")
    train_contexts: tuple[float, ...] = _field(
        (), "C_train: the feature's training values (several features: d values per context, in the order "
            "of --context-features); empty means the paper's set, or the rule of jcpl_jax.envs.features "
            "(multiples of each default; several features: their grid)")
    eval_contexts: tuple[float, ...] = _field((), "C_eval: the evaluation values; empty and several as for C_train")
    eval_episodes: int = _field(20, "evaluation episodes per eval context at the end of training; 0 skips")
    log_every: int = _field(1000, "env steps per point of the learning curves")
    out: str = _field("", "run folder; empty means runs/<env>-<method>-seed<seed>")
    sac: SACConfig = dataclasses.field(default_factory=SACConfig)
    encoder: EncoderConfig = dataclasses.field(default_factory=EncoderConfig)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)

    @staticmethod
    def from_dict(d: dict) -> "RunConfig":
        """Inverse of `to_dict`, also of its strict JSON (a non-finite float read back as None: NaN)."""
        def fields(cls, values: dict) -> dict:
            types = {f.name: f.type for f in dataclasses.fields(cls)}
            return {k: tuple(v) if isinstance(v, list) else
                    math.nan if v is None and types.get(k) in (float, "float") else v for k, v in values.items()}

        d = dict(d)
        sac, enc = SACConfig(**fields(SACConfig, d.pop("sac"))), EncoderConfig(**fields(EncoderConfig, d.pop("encoder")))
        return RunConfig(sac=sac, encoder=enc, **fields(RunConfig, d))


# ---- command line generated from the fields ---------------------------------------------------

def _flag(name: str) -> str:
    return "--" + name.replace("_", "-")


def add_arguments(parser: argparse.ArgumentParser, cls, defaults: Any = None,
                  exclude: tuple[str, ...] = ()) -> None:
    """Adds one flag per field of `cls` (nested config dataclasses included), but `exclude`."""
    hints = typing.get_type_hints(cls)
    instance = defaults if defaults is not None else cls()
    group = parser.add_argument_group(cls.__name__, (cls.__doc__ or "").strip().splitlines()[0])
    for f in dataclasses.fields(cls):
        hint = hints[f.name]
        default = getattr(instance, f.name)
        if f.name in exclude:
            continue
        if dataclasses.is_dataclass(hint):
            add_arguments(parser, hint, default)
            continue
        kwargs: dict[str, Any] = {"default": default, "help": f.metadata["help"] + " (default: %(default)s)"}
        if typing.get_origin(hint) is tuple:
            item = typing.get_args(hint)[0]
            kwargs.update({int: dict(type=_positive_int, metavar="N"), float: dict(type=_float, metavar="X"),
                           str: dict(type=str, metavar="NAME")}[item], nargs="+")
        elif hint is int:
            kwargs.update(type=_int)
        elif hint is float:
            kwargs.update(type=_float)
        else:
            kwargs.update(type=str)
        if "choices" in f.metadata:
            kwargs["choices"] = f.metadata["choices"]
        group.add_argument(_flag(f.name), dest=f.name, **kwargs)


def from_arguments(cls, ns: argparse.Namespace, **overrides):
    """Builds `cls` (and its nested configs) from parsed flags; `overrides` fill excluded fields."""
    hints = typing.get_type_hints(cls)
    values = {}
    for f in dataclasses.fields(cls):
        if f.name in overrides:
            values[f.name] = overrides[f.name]
        elif dataclasses.is_dataclass(hints[f.name]):
            values[f.name] = from_arguments(hints[f.name], ns)
        else:
            v = getattr(ns, f.name)
            values[f.name] = tuple(v) if isinstance(v, list) else v
    return cls(**values)


def _int(text: str) -> int:
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not an integer: {text!r}") from None


def _positive_int(text: str) -> int:
    v = _int(text)
    if v <= 0:
        raise argparse.ArgumentTypeError(f"must be a positive integer, got {v}")
    return v


def _float(text: str) -> float:
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports a bad flag in one line (no usage dump) and exits with status 2."""

    def error(self, message: str) -> typing.NoReturn:
        self.exit(2, f"{self.prog}: error: {message} (see --help)\n")

