"""Measures against direct NumPy computations; normalisation and references."""

import numpy as np
import pytest
from scipy import stats

from jcpl_jax import files
from jcpl_jax.measures import analysis, metrics, references


def test_iqm_matches_a_trimmed_mean():
    x = np.random.default_rng(0).normal(size=(200, 10))
    assert metrics.iqm(x) == pytest.approx(stats.trim_mean(x.ravel(), 0.25), rel=1e-12)
    assert metrics.iqm(np.arange(8.0)) == pytest.approx(np.mean([2, 3, 4, 5]))


def test_iqm_is_rliables_aggregate_iqm_bitwise():
    """`iqm` and its per-replication form stand in for rliable's `aggregate_iqm` (scipy's
    trim_mean): the same float, to the bit, for every shape (odd sizes, ties, 25% cuts that round down)."""
    from rliable import metrics as rl_metrics

    rng = np.random.default_rng(4)
    for shape in [(1, 1), (3, 1), (7, 3), (10, 11), (200, 10), (13, 5)]:
        for x in (rng.normal(size=shape), rng.integers(0, 3, size=shape).astype(float)):
            assert metrics.iqm(x) == float(rl_metrics.aggregate_iqm(x))
            rows = np.stack([x, x[::-1], x * 2.0])
            assert metrics._iqm_rows(rows).tolist() == [float(rl_metrics.aggregate_iqm(r)) for r in rows]


def _rliable(score_dict, statistic, reps, seed):
    """rliable's own stratified bootstrap, seeded as the paper's code would (its draws use the global generator)."""
    import warnings

    from rliable import library as rly

    saved = np.random.get_state()
    np.random.seed(seed)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", category=FutureWarning)
            return rly.get_interval_estimates(score_dict, statistic, reps=reps)
    finally:
        np.random.set_state(saved)


@pytest.mark.parametrize("shape", [(200, 11), (6, 3), (7, 1), (31, 4)])
def test_the_vectorised_bootstraps_are_rliables_and_archs_to_the_bit(shape, monkeypatch):
    """The intervals and profiles come from one array of replications, not 2000 Python calls: they
    must be rliable's `get_interval_estimates` (stratified) and arch's `IIDBootstrap` (agents),
    bit for bit, whatever the shape, and the same when the replications come in many blocks."""
    from arch.bootstrap import IIDBootstrap
    from rliable import metrics as rl_metrics

    rng = np.random.default_rng(shape[0])
    taus = np.linspace(-0.5, 1.5, 41)
    scores = {m: rng.normal(size=shape) + i for i, m in enumerate(("hidden", "jcpl", "default"))}
    scores["ties"] = rng.choice(taus[::4], size=shape)  # scores equal to taus and to each other
    every = {"all": np.ones(shape[1], bool)}
    aggregate = lambda x: np.array([rl_metrics.aggregate_iqm(x)])
    points, cis = _rliable(scores, aggregate, 300, 7)
    ours = metrics.iqm_intervals(scores, every, reps=300, seed=7)
    assert {m: ours[m]["all"] for m in scores} == {m: (float(points[m][0]), *map(float, cis[m][:, 0])) for m in scores}
    profile = lambda x: np.mean(x[..., None] > taus, axis=tuple(range(x.ndim)))
    curves, bands = _rliable(scores, profile, 200, 3)
    our_curves, our_bands = metrics.performance_profiles(scores, taus, reps=200, seed=3)
    for m in scores:
        assert np.array_equal(our_curves[m], curves[m]) and np.array_equal(our_bands[m], bands[m])
    agents = metrics.iqm_intervals(scores, every, reps=300, seed=2, resample="agents")
    for m, x in scores.items():
        theirs = IIDBootstrap(x, seed=np.random.default_rng(2)).conf_int(aggregate, reps=300, method="percentile", size=0.95)
        assert agents[m]["all"][1:] == (float(theirs[0, 0]), float(theirs[1, 0]))
    monkeypatch.setattr(metrics, "_BLOCK", 3 * shape[0] * shape[1])  # three replications per block
    assert metrics.iqm_intervals(scores, every, reps=300, seed=7) == ours
    assert metrics.iqm_intervals(scores, every, reps=300, seed=2, resample="agents") == agents
    assert all(np.array_equal(b, our_bands[m]) for m, b in metrics.performance_profiles(scores, taus, reps=200, seed=3)[1].items())


def test_ci_contains_the_point_estimate_and_subsets_are_respected():
    rng = np.random.default_rng(1)
    x = rng.normal(size=(200, 6)) + np.arange(6)  # contexts of increasing score
    subsets = {"interpolation": np.arange(6) < 3, "extrapolation": np.arange(6) >= 3, "all": np.ones(6, bool)}
    out = metrics.iqm_intervals({"m": x}, subsets, reps=500)["m"]
    for name, mask in subsets.items():
        point, lo, hi = out[name]
        assert lo < point < hi
        assert point == pytest.approx(stats.trim_mean(x[:, mask].ravel(), 0.25))
    assert out["interpolation"][0] < out["extrapolation"][0]


def test_bootstrap_is_stratified_by_context():
    """Context 0 always scores 0 and context 1 always 1: resampling runs *within* each context
    keeps every bootstrap IQM at 0.5 (a pooled bootstrap would not)."""
    x = np.stack([np.zeros(200), np.ones(200)], 1)
    point, lo, hi = metrics.iqm_intervals({"m": x}, {"all": np.ones(2, bool)}, reps=300)["m"]["all"]
    assert point == lo == hi == 0.5
    pooled = np.random.default_rng(0).choice(x.ravel(), size=(300, 400))
    assert np.std([stats.trim_mean(p, 0.25) for p in pooled]) > 0.01


def test_bootstrap_is_reproducible():
    x = np.random.default_rng(2).normal(size=(50, 4))
    a = metrics.iqm_intervals({"m": x}, {"all": np.ones(4, bool)}, reps=200, seed=3)
    b = metrics.iqm_intervals({"m": x}, {"all": np.ones(4, bool)}, reps=200, seed=3)
    assert a == b


def test_seed_level_intervals_resample_agents_not_episodes():
    """Two trained agents per context, each with its own offset and 20 low-noise episodes: the
    paper's seeds x episodes CI is narrow, the seed-level CI spans the agents' spread."""
    rng = np.random.default_rng(4)
    offsets = rng.normal(0, 1.0, size=(10, 3, 1))  # per-agent, per-context quality
    returns = offsets + rng.normal(0, 0.01, size=(10, 3, 20))
    assert metrics.seed_matrix(returns).shape == (10, 3)
    np.testing.assert_allclose(metrics.seed_matrix(returns), returns.mean(2))
    mask = {"all": np.ones(3, bool)}
    _, lo_ep, hi_ep = metrics.iqm_intervals({"m": metrics.score_matrix(returns)}, mask, reps=500)["m"]["all"]
    point, lo, hi = metrics.iqm_intervals({"m": metrics.seed_matrix(returns)}, mask, reps=500)["m"]["all"]
    assert lo < point < hi
    assert point == pytest.approx(stats.trim_mean(metrics.seed_matrix(returns).ravel(), 0.25))
    assert hi - lo > 1.5 * (hi_ep - lo_ep)


def test_normalisation_maps_random_to_0_and_default_to_1():
    rng = np.random.default_rng(3)
    rand = rng.normal(-1000, 50, size=(10, 5, 20))
    default = rng.normal(-200, 30, size=(10, 5, 20))
    r_mean, d_mean = metrics.reference_mean(rand), metrics.reference_mean(default)
    np.testing.assert_allclose(metrics.normalise(metrics.score_matrix(rand), r_mean, d_mean).mean(0), 0, atol=1e-12)
    np.testing.assert_allclose(metrics.normalise(metrics.score_matrix(default), r_mean, d_mean).mean(0), 1, atol=1e-12)


def test_anchored_scores_give_the_default_agent_1_and_random_0_where_the_papers_do_not():
    """Bimodal default agents (MountainCar's: each seed reaches the goal or never does): the paper's
    normalisation (IQM of scores normalised by the references' means) scores the default agent far
    from 1 against itself; the anchored one, per context the IQM normalised by the references'
    IQM, gives it exactly 1 and random exactly 0, on every subset of contexts."""
    rng = np.random.default_rng(4)
    rand = rng.normal(20, 5, size=(10, 6, 20))
    reach = (np.arange(10) < 7)[:, None, None]  # seven of ten default agents reach the goal
    default = np.where(reach, 99.0, -1.0) + rng.normal(0, 1, size=(10, 6, 20))
    default[:, 0] += 100.0  # a context where the default agent is far ahead of random
    r_mean, d_mean = metrics.reference_mean(rand), metrics.reference_mean(default)
    papers = metrics.iqm(metrics.normalise(metrics.seed_matrix(default), r_mean, d_mean))
    r_iqm, d_iqm = metrics.reference_iqm(rand), metrics.reference_iqm(default)
    assert r_iqm.shape == (6,) and abs(papers - 1) > 0.05
    for cols in (slice(None), [0, 2], [1]):
        refs = (r_iqm[cols], d_iqm[cols])
        assert metrics.anchored(metrics.seed_matrix(default)[:, cols], *refs) == 1.0
        assert metrics.anchored(metrics.seed_matrix(rand)[:, cols], *refs) == 0.0
    # halfway between the references at every context: 0.5; a degenerate context is left out
    half = np.broadcast_to((r_iqm + d_iqm) / 2, (3, 6))
    assert metrics.anchored(half, r_iqm, d_iqm) == pytest.approx(0.5)
    flat = d_iqm.copy()
    flat[3] = r_iqm[3]
    assert metrics.anchored(half, r_iqm, flat) == pytest.approx(0.5)
    with pytest.raises(ValueError, match="every context is degenerate"):
        metrics.anchored(half, r_iqm, r_iqm)


def test_anchored_difference_separates_only_separated_methods():
    rng = np.random.default_rng(5)
    r_iqm, d_iqm = np.zeros(5), np.full(5, 10.0)
    a, b = rng.normal(8, 1, (10, 5)), rng.normal(5, 1, (12, 5))
    point, low, high = metrics.anchored_difference(a, b, r_iqm, d_iqm, reps=500)
    assert point == pytest.approx(metrics.anchored(a, r_iqm, d_iqm) - metrics.anchored(b, r_iqm, d_iqm))
    assert 0 < low < point < high
    same = metrics.anchored_difference(a, a + rng.normal(0, 0.01, a.shape), r_iqm, d_iqm, reps=500)
    assert same[1] < 0 < same[2]
    # the CI is over agents: ten agents with a common offset per agent widen it, the episodes cannot
    wide = metrics.anchored_difference(a + rng.normal(0, 3, (10, 1)), b, r_iqm, d_iqm, reps=500)
    assert wide[2] - wide[1] > 2 * (high - low)


def test_degenerate_contexts_become_nan_not_infinite():
    r, d = np.array([-10.0, 5.0]), np.array([-2.0, 5.0])
    out = metrics.normalise(np.array([[-6.0, 7.0]]), r, d)
    assert out[0, 0] == 0.5 and np.isnan(out[0, 1])
    assert metrics.degenerate(r, d).tolist() == [False, True]


def test_degenerate_contexts_are_chosen_from_the_references_alone():
    """Pendulum-like references: where the default agent is worse than random (the span is negative)
    the ratio would rank methods backwards; where it is barely better (CartPole at tau = 0.2: 2.7
    vs 2.6) it would explode. Both are left out, for every method alike; the others normalise."""
    rand = np.array([-1956.0, -1843.0, -1566.0, -1060.0, -981.0, 2.6])
    default = np.array([-2174.0, -1923.0, -131.0, -905.0, -931.0, 2.7])
    assert metrics.return_scale(rand, default) == 2174.0
    # spans: -218, -80 (negative), 1435, 155 (> 5% of 2174 = 108.7), 50 (< 108.7), 0.1 (tiny)
    assert metrics.degenerate(rand, default).tolist() == [True, True, False, False, True, True]
    assert metrics.degenerate(rand, default, min_span_fraction=0.01).tolist() == [True, True, False, False, False, True]
    scores = np.array([[-1000.0, -1000.0, -500.0, -900.0, -950.0, 200.0]])
    out = metrics.normalise(scores, rand, default)
    assert np.isnan(out[0, [0, 1, 4, 5]]).all()
    np.testing.assert_allclose(out[0, [2, 3]], [(-500 + 1566) / 1435, (-900 + 1060) / 155])


def test_score_matrix_keeps_contexts_as_tasks():
    r = np.arange(2 * 3 * 4).reshape(2, 3, 4)  # seeds, contexts, episodes
    m = metrics.score_matrix(r)
    assert m.shape == (8, 3)
    np.testing.assert_array_equal(np.sort(m[:, 1]), np.sort(r[:, 1, :].ravel()))


def test_auc_of_a_known_curve():
    step = np.array([1000, 2000, 3000, 4000])
    returns = np.array([[1.0, 2.0, np.nan, 4.0], [0.0, 0.0, 0.0, 0.0]])
    np.testing.assert_allclose(metrics.auc(step, returns), [np.trapezoid([1, 2, 4], [1, 2, 4]), 0.0])


def _write_reference(tmp_path, kind, env="pendulum", contexts=(0.1, 1.0), steps=-1, value=0.0):
    scores = tmp_path / f"{kind}-scores.npz"
    files.write_npz(str(scores), returns=np.full((2, len(contexts), 3), value), lengths=np.zeros((2, len(contexts), 3)),
                      env=np.array(env), contexts=np.array(contexts, np.float32), interpolation=np.ones(len(contexts), bool),
                      methods=np.array([kind, kind]), seeds=np.array([0, 1]), episodes=np.int64(3),
                      train_steps=np.int64(steps))
    references.save(str(tmp_path), kind, str(scores))


def test_missing_reference_names_the_command(tmp_path):
    with pytest.raises(ValueError, match=r"`random` reference is missing .* make it with: python -m jcpl_jax.evaluate --random --env pendulum"):
        references.load(str(tmp_path), "pendulum", "random", np.array([0.1, 1.0]))


def test_stale_references_are_refused(tmp_path):
    _write_reference(tmp_path, "random", value=-5.0)
    np.testing.assert_allclose(references.load(str(tmp_path), "pendulum", "random", np.array([0.1, 1.0])), [-5, -5])
    with pytest.raises(ValueError, match="other contexts"):
        references.load(str(tmp_path), "pendulum", "random", np.array([0.1, 2.0]))
    with pytest.raises(ValueError, match="reference of pendulum, not cartpole"):
        references.load(str(tmp_path), "cartpole", "random", np.array([0.1, 1.0]))
    _write_reference(tmp_path, "default", steps=30000)
    with pytest.raises(ValueError, match="trained for 30000 env steps, the scores for 2000"):
        references.load(str(tmp_path), "pendulum", "default", np.array([0.1, 1.0]), train_steps=2000)


def test_random_forest_recovers_an_informative_latent_and_not_noise():
    rng = np.random.default_rng(0)
    contexts = np.linspace(0.1, 2.0, 8)
    informative = np.stack([np.broadcast_to(contexts[:, None], (8, 10)), rng.normal(size=(8, 10))], -1)[None]
    noise = rng.normal(size=(1, 8, 10, 2))
    good, bad = analysis.latent_mse(informative, contexts)[0], analysis.latent_mse(noise, contexts)[0]
    assert good < 0.01 < 0.2 < bad  # Var(contexts) ~ 0.37


def test_table4_of_a_grid_without_latents_says_so():
    from jcpl_jax.measures import tables

    mse = {"jcpl": {"mean": 0.1234}, "hidden-x": {"mean": 2.0}}
    text = tables.table4([{"env": "pendulum", "latent_mse": mse}])
    assert text.splitlines()[2:] == ["| env | jcpl | hidden-x |", "| --- | --- | --- |", "| pendulum | 0.1234 | 2 |"]
    empty = tables.table4([{"env": "pendulum", "latent_mse": {}}])  # a grid of hidden and default
    assert empty.startswith("**Table 4.**") and "no method with a latent" in empty and "|" not in empty


def test_divergence_bound_and_first_crossing():
    from jcpl_jax import envs
    from jcpl_jax.measures import divergence

    pendulum, cartpole = envs.make("pendulum"), envs.make("cartpole")
    # -(pi^2 + 0.1 * 8^2 + 0.001 * 2^2) <= r <= 0; with alpha = 0 the bounds are those over 1 - gamma,
    # the upper one 0: Pendulum's rewards are never positive
    lower, upper = divergence.q_bounds(pendulum, 0.99, 0.0)
    assert abs(lower + 1627.36) < 0.01 and upper == 0.0
    # the entropy bonus: at most alpha * log 4 per step (uniform torque on [-2, 2]), on either side
    lower1, upper1 = divergence.q_bounds(pendulum, 0.99, 1.0)
    assert abs(upper1 - 100 * np.log(4)) < 1e-6 and abs(lower - lower1 - 100 * np.log(4)) < 1e-6
    # CartPole's 1 per step: no true Q above 1 / (1 - gamma) = 100
    assert abs(divergence.q_bounds(cartpole, 0.99, 0.0)[1] - 100.0) < 1e-9
    q = np.array([[0.0, -2000.0, -1700.0, -10.0], [-100.0, -100.0, -100.0, -100.0],
                  [5000.0, 0.0, 0.0, 3000.0], [-5.0, -50.0, 20.0, -50.0]])
    alpha = np.zeros_like(q)
    alpha[3] = 0.1  # Q may reach 0.1 * log 4 / (1 - gamma) = 13.9 above the rewards' 0: 20 does not
    learning = np.array([False, True, True, True])
    np.testing.assert_array_equal(divergence.first_divergence(q, alpha, learning, pendulum, 0.99), [1, -1, 3, 2])
    rows = divergence.describe(np.array([400, -1, 800]), ["jcpl", "jcpl", "hidden"], [0, 1, 2])
    assert rows == [{"method": "jcpl", "seed": 0, "env_step": 400}, {"method": "hidden", "seed": 2, "env_step": 800}]


def test_latent_mse_under_both_protocols():
    """A latent that encodes the context recovers it under either protocol; one that ignores it
    scores about the targets' variance; the authors' per-step latents drop rows after an episode
    ended (NaN)."""
    from jcpl_jax.measures import analysis

    rng = np.random.default_rng(0)
    contexts = np.array([0.1, 0.5, 1.0, 2.0, 5.0])
    # episode-end: [seeds, contexts, episodes, latent]
    good = np.concatenate([np.broadcast_to(contexts[None, :, None, None], (2, 5, 8, 1)),
                           rng.normal(0, 0.01, (2, 5, 8, 1))], -1)
    bad = rng.normal(size=(2, 5, 8, 2))
    var = contexts.var()
    assert analysis.latent_mse(good, contexts).max() < 0.05 * var
    assert analysis.latent_mse(bad, contexts).min() > 0.5 * var
    # authors: [seeds, contexts, steps, latent], the first step's latent 0 for every context
    steps = np.concatenate([np.broadcast_to(contexts[None, :, None, None], (2, 5, 20, 1)),
                            rng.normal(0, 0.01, (2, 5, 20, 1))], -1)
    steps[:, :, 0] = 0.0
    steps[:, :2, 10:] = np.nan  # two contexts' episodes ended after 10 steps
    mse = analysis.latent_mse_authors(steps, contexts)
    assert mse.shape == (2,) and np.isfinite(mse).all() and mse.max() < 0.5 * var
    # the authors' Pendulum mislabel: CartPole's tau values as targets give an MSE of their scale
    taus = np.array([0.002, 0.003, 0.006, 0.009, 0.015])
    assert analysis.latent_mse_authors(steps, taus).max() < taus.var() + 1e-9
    # forests fitted in two processes: the same numbers, bit for bit, in the seeds' order; every
    # label's forests in one pool (the path `latent_mse(..., jobs=2)` takes: its "b" checks that)
    assert np.array_equal(analysis.latent_mse_authors(steps, contexts, jobs=2), mse)
    by_label = analysis.latent_mse_by_label({"b": bad, "g": good}, contexts, jobs=2)
    assert list(by_label) == ["b", "g"]
    assert np.array_equal(by_label["b"], analysis.latent_mse(bad, contexts))
    assert np.array_equal(by_label["g"], analysis.latent_mse(good, contexts))
    assert np.array_equal(analysis.latent_mse_by_label({"s": steps}, contexts, "authors")["s"], mse)
    with pytest.raises(ValueError, match="unknown latent protocol 'paper'"):
        analysis.latent_mse_by_label({"s": steps}, contexts, "paper")


def test_forest_jobs_share_the_cores_among_the_envs_measured_at_once(monkeypatch):
    from jcpl_jax.running import grid

    monkeypatch.setattr("os.cpu_count", lambda: 16)
    assert grid._measure_workers(None) == 4
    assert grid._forest_jobs(4, 1) == 16 and grid._forest_jobs(4, 4) == 4 and grid._forest_jobs(4, 8) == 4
    assert grid._forest_jobs(0, 4) == 1  # inline measures: one process
    monkeypatch.setattr("os.cpu_count", lambda: 2)
    assert grid._measure_workers(None) == 0


def test_each_envs_measures_get_the_cores_the_envs_after_it_leave(monkeypatch, tmp_path):
    """The grid's pipeline with its device part stubbed: CartPole's measures share 16 cores with the
    three envs measured after it (4 processes), the last env's take every core."""
    import concurrent.futures

    from jcpl_jax.running import grid, guard

    submitted = []

    class Pool:  # the measure workers, run in place
        def __init__(self, *args, **kwargs):
            pass

        def submit(self, fn, env_dir, reps, protocol, jobs):
            submitted.append((env_dir, jobs))
            done = concurrent.futures.Future()
            done.set_result(({"env": env_dir}, 0.0))
            return done

        def shutdown(self, **kwargs):
            pass

    monkeypatch.setattr("os.cpu_count", lambda: 16)
    monkeypatch.setattr(grid.concurrent.futures, "ProcessPoolExecutor", Pool)
    monkeypatch.setattr(grid, "plan", lambda env, config, s: grid.EnvJob(env, config, env, env))  # finished
    envs = ["cartpole", "pendulum", "mountaincar", "ant"]
    s = grid.GridSettings(out=str(tmp_path / "grid"), labels=("hidden",), seeds=1, episodes=1)  # it locks its root
    summaries, _ = grid.run_grid({env: None for env in envs}, s, guard.RunGuard(hard_exit=False))
    assert submitted == [("cartpole", 4), ("pendulum", 5), ("mountaincar", 8), ("ant", 16)]
    assert [x["env"] for x in summaries] == envs



def test_a_later_envs_compile_counts_only_the_wait_its_preparation_left(monkeypatch, tmp_path):
    """The grid prepares env k+1 (traces, starts its compiles) while env k trains: the first env's
    "compile (waited for)" is its whole preparation, a later one's only what the driver waited for
    after the env before (here none: each preparation, 0.3 s, ends within the training, 0.6 s)."""
    import time

    from jcpl_jax.running import grid, guard

    def prepare(job, s):
        time.sleep(0.3)
        job.trainer = "stub"
        return job

    def train_and_evaluate(job, s, g, timings, prepare_wait=0.0):
        timings[f"{job.env}: compile (waited for)"] = prepare_wait + 0.01  # and the programs' own waits
        time.sleep(0.6)

    monkeypatch.setattr(grid, "plan", lambda env, config, s: grid.EnvJob(env, config, env, env))
    monkeypatch.setattr(grid, "prepare", prepare)
    monkeypatch.setattr(grid, "train_and_evaluate", train_and_evaluate)
    monkeypatch.setattr(grid.parallel, "is_writer", lambda: False)  # no measures
    envs = ["cartpole", "pendulum", "mountaincar"]
    s = grid.GridSettings(out=str(tmp_path / "grid"), labels=("hidden",), seeds=1, episodes=1)  # it locks its root
    _, timings = grid.run_grid({env: None for env in envs}, s, guard.RunGuard(hard_exit=False))
    waited = [timings[f"{env}: compile (waited for)"] for env in envs]
    assert 0.3 <= waited[0] < 0.5 and all(0.01 <= w < 0.15 for w in waited[1:]), waited

def test_agent_bootstrap_keeps_an_agents_contexts_together():
    """Scores that share an agent effect across contexts (a good seed is good everywhere): redrawing
    each context's agents independently averages the effect away, redrawing whole agents keeps it.
    Same point estimate; the agent-level CI is the wider one, and it is seeded."""
    rng = np.random.default_rng(7)
    x = rng.normal(size=(10, 1)) + 0.1 * rng.normal(size=(10, 8))  # [agents, contexts]
    every = {"all": np.ones(8, bool)}
    runs = metrics.iqm_intervals({"m": x}, every, reps=1000, resample="runs")["m"]["all"]
    agents = metrics.iqm_intervals({"m": x}, every, reps=1000, resample="agents")["m"]["all"]
    assert runs[0] == agents[0] == metrics.iqm(x)
    assert agents[1] < agents[0] < agents[2]
    assert (agents[2] - agents[1]) > 2 * (runs[2] - runs[1])
    again = metrics.iqm_intervals({"m": x}, every, reps=1000, resample="agents")["m"]["all"]
    assert again == agents
    other = metrics.iqm_intervals({"m": x}, every, reps=1000, resample="agents", seed=1)["m"]["all"]
    assert other != agents
    with pytest.raises(ValueError, match="unknown resampling 'seeds'"):
        metrics.iqm_intervals({"m": x}, every, resample="seeds")


def test_the_summarys_iqm_measures_split_by_subset_are_those_of_one_bootstrap_over_all():
    # report submits one bootstrap per measure and subset (the measures' critical path): each subset
    # seeds its own draws, so the pieces are the whole call's numbers, labels and order
    from jcpl_jax.measures import report

    rng = np.random.default_rng(0)
    returns = {l: rng.normal(size=(3, 5, 4)) + i for i, l in enumerate(("hidden", "jcpl", "default"))}
    rand, default = np.full(5, -1.0), np.full(5, 3.0)
    subsets = metrics.subset_masks(np.array([True, True, False, False, True]))
    split = report.iqm_measures(returns, rand, default, subsets, reps=100)
    runs = {l: metrics.score_matrix(r) for l, r in returns.items()}
    whole = metrics.iqm_intervals(runs, subsets, reps=100)
    assert split["iqm_raw"] == whole and list(split["iqm_raw"]["jcpl"]) == list(metrics.SUBSETS)
    seeds = {l: metrics.normalise(metrics.seed_matrix(r), rand, default) for l, r in returns.items()}
    assert split["iqm_seed"] == metrics.iqm_intervals(seeds, subsets, reps=100, resample="agents")
