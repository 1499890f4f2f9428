"""Seeds sharded over 4 (fake CPU) devices give each run what one device gives it, to float rounding
(the batched matmuls of 6 runs on one device and of 2 per device round differently) and what that
rounding grows into in a chaotic training run (see the tolerances)."""

import json
import os
import subprocess
import sys

import numpy as np

from jcpl_jax.config import EncoderConfig, RunConfig, SACConfig

# test_train.py's TINY and its mixed-method sweep: on one device this loads that sweep's programs
CONFIG = RunConfig(env="pendulum", steps=500, log_every=100,
                   sac=SACConfig(batch_size=16, learning_starts=200, hidden_sizes=(16, 16)),
                   encoder=EncoderConfig(context_list_size=4))
LABELS, SEEDS = ["hidden", "jcpl", "predictive"], [3, 4]  # 6 runs: padded to 8 on 4 devices


def measure() -> dict:
    """CONFIG's sweep trained and evaluated on every device of this process (as JSON-able lists)."""
    from jcpl_jax.running import sweep as sweep_lib
    from jcpl_jax.running import driver, evaluate_runs, programs

    trainer = programs.Trainer(CONFIG)
    sweep = sweep_lib.for_trainer(CONFIG, LABELS, SEEDS, trainer)
    result = driver.run_sweep(trainer, sweep, progress=False)
    returns = evaluate_runs.evaluate_sweep(trainer, result.state, sweep, 2).returns
    kernel = np.asarray(result.state.agent.params.critic["params"]["VmapMLP_0"]["Dense_0"]["kernel"])[:sweep.runs]
    return {"padding": sweep.padding, "shards": len(result.state.agent.params.log_alpha.sharding.device_set),
            "critic": np.asarray(result.metrics.update.critic_loss).tolist(), "returns": np.asarray(returns).tolist(),
            "kernel": kernel.tolist()}


def test_four_devices_match_one():
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4".strip()
    env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}
    here = os.path.dirname(__file__)
    script = ("import json, sys; sys.path.insert(0, sys.argv[1]); import jax; assert len(jax.devices()) == 4; "
              "import test_sharding; print(json.dumps(test_sharding.measure()))")
    proc = subprocess.run([sys.executable, "-c", script, here], env=env, capture_output=True, text=True, timeout=900,
                          cwd=os.path.join(here, ".."))
    assert proc.returncode == 0, proc.stderr[-3000:]
    four = json.loads(proc.stdout.strip().splitlines()[-1])
    one = measure()  # this process's one device
    assert [one["padding"], four["padding"]] == [0, 2] and [one["shards"], four["shards"]] == [1, 4]
    critic, returns, kernel = ((np.asarray(one[k]), np.asarray(four[k])) for k in ("critic", "returns", "kernel"))
    assert returns[1].shape == (6, 10, 2) and critic[1].shape == (6, 100)  # padded runs dropped
    # float32 batched matmuls round differently for 6 runs on one device than for 2 per device.
    # Most runs' parameters agree to float rounding (~1e-7); in a run with a latent a rounding
    # difference can flip a ReLU or the twin critics' min for one sample, and the runs then drift
    # apart (measured: 2 of 6 runs by ~1e-3 of the kernels' scale after 300 updates); 200
    # stochastic evaluation steps carry that into the returns (measured ~8e-3 of their scale).
    # The drift reaches the critic losses too: on a Zen 5 EPYC (AVX-512) at XLA's level 1
    # the two runs' losses differ by up to 2.0e-4 of their scale, the other four by <= 3.5e-7.
    # A run given another run's data or key differs by the scale itself.
    critic_diff, kernel_diff = np.abs(critic[0] - critic[1]), np.abs(kernel[0] - kernel[1])
    critic_scale, kernel_scale = max(1.0, np.abs(critic[0]).max()), np.abs(kernel[0]).max()
    assert np.median(critic_diff.max(1)) <= 1e-5 * critic_scale, critic_diff.max(1)
    assert critic_diff.max() <= 2e-3 * critic_scale, critic_diff.max()
    assert np.median(kernel_diff.reshape(6, -1).max(1)) <= 1e-5, kernel_diff.reshape(6, -1).max(1)
    assert kernel_diff.max() <= 1e-2 * kernel_scale, kernel_diff.max()
    assert np.abs(returns[0] - returns[1]).max() <= 2e-2 * np.abs(returns[0]).max()
