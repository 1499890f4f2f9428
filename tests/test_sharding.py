"""Seeds sharded over 4 (fake CPU) devices give each run what one device gives it, to float rounding
(the batched matmuls of 6 runs on one device and of 2 per device round differently) and what that
rounding grows into in a chaotic training run (see the tolerances)."""

import json
import os
import subprocess
import sys

SCRIPT = r'''
import json, jax, numpy as np
from jcpl_jax.config import EncoderConfig, RunConfig, SACConfig
from jcpl_jax.algorithm import evaluation
from jcpl_jax.running import sweep as sweep_lib
from jcpl_jax.running import driver, evaluate_runs, programs
from jcpl_jax.running.parallel import RunsAxis

assert len(jax.devices()) == 4, jax.devices()
config = RunConfig(env="pendulum", steps=500, log_every=100,
                   sac=SACConfig(batch_size=16, learning_starts=200, hidden_sizes=(16, 16)),
                   encoder=EncoderConfig(context_list_size=4))
labels, seeds = ["hidden", "jcpl", "predictive"], [0, 1]        # 6 runs: padded to 8 on 4 devices
out = {}
for name, axis in (("one", RunsAxis(jax.devices()[:1])), ("four", RunsAxis())):
    trainer = programs.Trainer(config, runs_axis=axis)
    sweep = sweep_lib.for_trainer(config, labels, seeds, trainer)
    result = driver.run_sweep(trainer, sweep, progress=False)
    ev = evaluate_runs.evaluate_sweep(trainer, result.state, sweep, 2)
    params = np.asarray(result.state.agent.params.critic["params"]["VmapMLP_0"]["Dense_0"]["kernel"])
    shards = len(result.state.agent.params.log_alpha.sharding.device_set)
    out[name] = dict(padding=sweep.padding, shards=shards, critic=result.metrics.update.critic_loss,
                     returns=ev.returns, kernel=params[:sweep.runs])
print(json.dumps({
    "padding": [out["one"]["padding"], out["four"]["padding"]],
    "shards": [out["one"]["shards"], out["four"]["shards"]],
    "critic_diff": float(np.max(np.abs(out["one"]["critic"] - out["four"]["critic"]))),
    "critic_diff_median_run": float(np.median(np.abs(out["one"]["critic"] - out["four"]["critic"]).max(1))),
    "critic_scale": float(np.max(np.abs(out["one"]["critic"]))),
    "returns_diff": float(np.max(np.abs(out["one"]["returns"] - out["four"]["returns"]))),
    "returns_scale": float(np.max(np.abs(out["one"]["returns"]))),
    "kernel_diff": float(np.max(np.abs(out["one"]["kernel"] - out["four"]["kernel"]))),
    "kernel_diff_median_run": float(np.median(np.abs(out["one"]["kernel"] - out["four"]["kernel"]).reshape(6, -1).max(1))),
    "kernel_scale": float(np.max(np.abs(out["one"]["kernel"]))),
    "shapes": [list(out["four"]["returns"].shape), list(out["four"]["critic"].shape)],
}))
'''


def test_four_devices_match_one():
    flags = f"{os.environ.get('XLA_FLAGS', '')} --xla_force_host_platform_device_count=4".strip()
    env = {**os.environ, "XLA_FLAGS": flags, "JAX_PLATFORMS": "cpu"}
    proc = subprocess.run([sys.executable, "-c", SCRIPT], env=env, capture_output=True, text=True, timeout=900,
                          cwd=os.path.join(os.path.dirname(__file__), ".."))
    assert proc.returncode == 0, proc.stderr[-3000:]
    r = json.loads(proc.stdout.strip().splitlines()[-1])
    assert r["padding"] == [0, 2] and r["shards"] == [1, 4]
    assert r["shapes"] == [[6, 10, 2], [6, 100]]  # padded runs dropped
    # float32 batched matmuls round differently for 6 runs on one device than for 2 per device.
    # Most runs' parameters agree to float rounding (~1e-7); in a run with a latent a rounding
    # difference can flip a ReLU or the twin critics' min for one sample, and the runs then drift
    # apart (measured: 2 of 6 runs by ~1e-3 of the kernels' scale after 300 updates); 200
    # stochastic evaluation steps carry that into the returns (measured ~8e-3 of their scale).
    # The drift reaches the critic losses too: on a Zen 5 EPYC (AVX-512) at XLA's level 1
    # the two runs' losses differ by up to 2.0e-4 of their scale, the other four by <= 3.5e-7.
    # A run given another run's data or key differs by the scale itself.
    assert r["critic_diff_median_run"] <= 1e-5 * max(1.0, r["critic_scale"]), r
    assert r["critic_diff"] <= 2e-3 * max(1.0, r["critic_scale"]), r
    assert r["kernel_diff_median_run"] <= 1e-5, r
    assert r["kernel_diff"] <= 1e-2 * r["kernel_scale"], r
    assert r["returns_diff"] <= 2e-2 * r["returns_scale"], r
