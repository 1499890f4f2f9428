"""Training curves for TensorBoard (tensorboardX, which brax already depends on), and optionally
Weights & Biases: one series per (method, seed) at every chunk boundary.

    <run folder>/tensorboard/<method>-seed<seed>/events.out.tfevents.*

On by default inside the run folder (`--no-tensorboard` turns it off, `--tensorboard DIR` moves
it): the files are small (a few scalars per run and chunk) and a researcher expects to point
`tensorboard --logdir` at a run without having asked for it first. Scalars (`SCALARS`): episodic
return of the episodes that ended in the chunk, critic / actor / temperature / predictor losses,
mean Q, alpha, entropy, and the sweep's env steps per second, each only for the runs whose
method computes it (`series`); the config's fields, the method and the seed as hparams, in the
run's own event file (TensorBoard's HParams dashboard, with episode_return as its metric).
"""

from __future__ import annotations

import os

import numpy as np

# name in the event files -> field of agent.UpdateMetrics (learning iterations' means)
LOSSES = {"loss/critic": "critic_loss", "loss/actor": "actor_loss", "loss/alpha": "alpha_loss",
          "loss/predictor": "predictor_loss", "q": "q", "alpha": "alpha", "entropy": "entropy"}
SCALARS = ("episode_return",) + tuple(LOSSES) + ("env_steps_per_s",)
PREDICTOR_SERIES = ("loss/predictor",)  # computed while the policy learns only by a predictor-training method


def series(label: str, config) -> tuple[str, ...]:
    """The SCALARS a run of method `label` logs: the predictor's loss only where its method trains
    the predictor while it learns (a two-phase predictive fits it in the warm-up: its identification
    curve is in curves.npz)."""
    from jcpl_jax import envs
    from jcpl_jax.algorithm import methods

    name, options = methods.parse_label(label, encoder_grad=config.encoder_grad,
                                        predictive_variant=config.predictive_variant,
                                        explicit_context=config.explicit_context)
    method = methods.make_method(name, envs.contexts_for(config), **options)
    skip = () if float(method.train_predictor) else PREDICTOR_SERIES
    return tuple(s for s in SCALARS if s not in skip)


def _flat(d: dict, prefix: str = "") -> dict:
    out = {}
    for k, v in d.items():
        if isinstance(v, dict):
            out.update(_flat(v, f"{prefix}{k}."))
        elif isinstance(v, float) and not np.isfinite(v):
            out[prefix + k] = str(v)  # TensorBoard's hparams refuse NaN (target_entropy's "-|A|")
        else:
            out[prefix + k] = v if isinstance(v, (int, float, str, bool)) else str(v)
    return out


def _chunk_means(metrics, n: int) -> dict[str, np.ndarray]:
    """[runs] means of one chunk's first n iterations: the return of the episodes that ended in it
    (NaN where none did), and each loss over the iterations that computed it."""
    done = np.asarray(metrics.episode_done)[:, :n].astype(np.float64)  # [R, n, N]
    ended = done.sum((1, 2))
    with np.errstate(invalid="ignore"):
        out = {"episode_return": np.where(ended > 0, (np.asarray(metrics.episode_return)[:, :n] * done).sum((1, 2))
                                          / np.maximum(ended, 1), np.nan)}
    has_actor = np.asarray(metrics.update.actor_steps)[:, :n] > 0
    for name, field in LOSSES.items():
        x = np.asarray(getattr(metrics.update, field), np.float64)[:, :n]
        if field in ("actor_loss", "alpha_loss", "entropy"):
            with np.errstate(invalid="ignore"):
                out[name] = np.where(has_actor.any(1), (x * has_actor).sum(1) / np.maximum(has_actor.sum(1), 1), np.nan)
        else:
            out[name] = x.mean(1)
    return out


class SweepLogger:
    """Writes each run's scalars at every chunk boundary (`chunk`), to TensorBoard event files in
    `folder` and, given a project, to one Weights & Biases run per sweep, whose local files go
    under `wandb_dir` (the run folder)."""

    def __init__(self, folder: str | None, labels, seeds, config, wandb_project: str | None = None,
                 wandb_dir: str | None = None):
        self.names = [f"{l}-seed{s}" for l, s in zip(labels, seeds)]
        self.series = [series(l, config) for l in labels]
        self.writers = []
        if folder is not None:
            from tensorboardX import SummaryWriter
            from tensorboardX.summary import hparams as hparams_summaries

            hparams = _flat(config.to_dict())
            for name, label, seed in zip(self.names, labels, seeds):
                w = SummaryWriter(os.path.join(folder, name), flush_secs=30)
                # into this writer's own file (tensorboardX's add_hparams opens a second writer,
                # whose file of the same timestamped name replaces the first in the same folder)
                for summary in hparams_summaries({**hparams, "method": label, "seed": int(seed)},
                                                 {"episode_return": 0.0}):
                    w.file_writer.add_summary(summary)
                self.writers.append(w)
        self.wandb = None
        if wandb_project:
            try:
                import wandb
            except ImportError:
                raise ValueError("--wandb needs the wandb package (pip install wandb)") from None
            # its files under the run folder (`wandb_dir`/wandb/), not the current directory; a run
            # still open in this process (a notebook's previous sweep) is finished first
            self.wandb = wandb.init(project=wandb_project, config=_flat(config.to_dict()), reinit="finish_previous",
                                    dir=wandb_dir, name=None if wandb_dir is None else os.path.basename(
                                        os.path.normpath(wandb_dir)))

    def chunk(self, steps: int, metrics, n: int, env_steps_per_s: float | None) -> None:
        """Logs one chunk: `metrics` [runs, iterations, ...] of which the first `n` ran; x = env steps per run."""
        means = _chunk_means(metrics, n)
        if env_steps_per_s is not None:
            means["env_steps_per_s"] = np.full(len(self.names), env_steps_per_s)
        logged = lambda i: ((name, float(v[i])) for name, v in means.items()
                            if name in self.series[i] and np.isfinite(v[i]))
        for i, w in enumerate(self.writers):
            for name, value in logged(i):
                w.add_scalar(name, value, steps)
        if self.wandb is not None:
            self.wandb.log({f"{run}/{name}": value for i, run in enumerate(self.names) for name, value in logged(i)},
                           step=steps)

    def close(self) -> None:
        for w in self.writers:
            w.close()
        if self.wandb is not None:
            self.wandb.finish()


def read_scalars(folder: str) -> dict[str, dict[str, list[tuple[int, float]]]]:
    """run name -> tag -> [(step, value)] from the event files under `folder` (tests, notebooks).

    Reads the TFRecord framing (length, its CRC, the Event proto, its CRC) with tensorboardX's
    own protobufs, so no TensorFlow or tensorboard package is needed."""
    import struct

    from tensorboardX.proto import event_pb2

    out: dict[str, dict[str, list[tuple[int, float]]]] = {}
    for name in sorted(os.listdir(folder)):
        tags: dict[str, list[tuple[int, float]]] = {}
        run = os.path.join(folder, name)
        for file in sorted(f for f in os.listdir(run) if "tfevents" in f):
            with open(os.path.join(run, file), "rb") as f:
                data = f.read()
            at = 0
            while at + 12 <= len(data):
                (length,) = struct.unpack("<Q", data[at:at + 8])
                event = event_pb2.Event.FromString(data[at + 12:at + 12 + length])
                at += 12 + length + 4
                for v in event.summary.value:
                    if v.HasField("simple_value"):
                        tags.setdefault(v.tag, []).append((event.step, v.simple_value))
        out[name] = tags
    return out
