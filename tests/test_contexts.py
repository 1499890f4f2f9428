"""The paper's context sets (Table 5), their validation and the interpolation/extrapolation split."""

import math

import numpy as np
import pytest

from jcpl_jax import contexts
from jcpl_jax.envs import REGISTRY


def test_every_paper_env_has_table5_sets():
    assert set(contexts.CONTEXT_SETS) == {"cartpole", "pendulum", "mountaincar", "ant"}
    pend = contexts.context_set("pendulum")
    assert pend.feature == "l" and pend.default == 1.0
    assert pend.train == (0.07, 0.16, 0.34, 0.73, 1.58)
    assert len(pend.eval) == 10 and pend.eval[0] == 0.01 and pend.eval[-1] == 10.0
    assert contexts.context_set("cartpole").train == (0.007, 0.012, 0.021, 0.034, 0.057)
    assert contexts.context_set("mountaincar").train == (-5.0, -3.0, -1.0, 1.0, 3.0, 5.0)
    assert contexts.context_set("ant").default == 10.0
    assert len(contexts.context_set("ant").eval) == 11


@pytest.mark.parametrize("env", sorted(contexts.CONTEXT_SETS))
def test_sets_are_valid_and_disjoint(env):
    cs = contexts.context_set(env)
    cs.validate(cs.train)
    cs.validate(cs.eval)
    cs.validate([cs.default])
    assert not set(cs.train) & set(cs.eval)


def test_split_pendulum():
    cs = contexts.context_set("pendulum")
    interp, extrap = contexts.split(cs.eval, cs.train)
    np.testing.assert_allclose(interp, [0.1, 0.22, 0.46, 1.0])
    np.testing.assert_allclose(extrap, [0.01, 0.02, 0.05, 2.15, 4.64, 10.0])


def test_split_mountaincar_bounds_are_inclusive():
    mask = contexts.interpolation_mask([-5.0, -5.5, 5.0, 5.01, 0.0], [-5.0, 5.0])
    assert mask.tolist() == [True, False, True, False, True]


@pytest.mark.parametrize(
    "env, value, fragment",
    [
        ("pendulum", 0.0, "must lie in (0.0, inf), got 0.0"),
        ("pendulum", -1.0, "got -1.0"),
        ("cartpole", 0.0, "'tau'"),
        ("ant", -3.0, "'mass_torso'"),
        ("mountaincar", math.nan, "must be finite, got nan"),
        ("pendulum", math.inf, "must be finite, got inf"),
    ],
)
def test_invalid_values_name_env_feature_and_value(env, value, fragment):
    with pytest.raises(ValueError) as err:
        contexts.context_set(env).validate([1.0, value] if env != "ant" else [25.0, value])
    msg = str(err.value)
    assert msg.startswith(f"{env}:") and fragment in msg
    assert contexts.context_set(env).feature in msg


def test_empty_set_is_rejected():
    with pytest.raises(ValueError, match=r"pendulum: the train set of context feature 'l' is empty"):
        contexts.context_set("pendulum").validate([], what="train set")


def test_unknown_env_lists_known():
    with pytest.raises(ValueError, match="unknown environment 'humanoid'; known: ant, cartpole"):
        contexts.context_set("humanoid")


def test_every_registered_env_has_a_context_set():
    """The paper's envs their Table 5 sets; the other MJX bodies the rule's sets of mass_torso."""
    from jcpl_jax import envs
    from jcpl_jax.envs import features

    for name in REGISTRY:
        base = name.split("-")[0]
        if base in contexts.CONTEXT_SETS:
            assert envs.contexts_of(name) == contexts.CONTEXT_SETS[base]
        else:
            assert envs.contexts_of(name) == features.context_set(name, "mass_torso")
            assert envs.contexts_of(name).train == (3.536, 7.071, 14.14, 28.28) and 10.0 in envs.contexts_of(name).eval


def test_a_context_sets_shape_is_that_of_its_default():
    one = contexts.ContextSet("toy", "k", "a constant", "", np.float32(1.0), (0.5, 2.0), (0.25, 4.0))
    assert one.dim == 0 and one.shape == () and one.features == ("k",)
    two = contexts.ContextSet("toy", "k,m", "a constant; a mass", "; kg", (1.0, 2.0), ((0.5, 1.0), (2.0, 4.0)),
                              ((0.25, 0.5), (4.0, 8.0)), lower=(0.0, 0.0))
    assert two.dim == 2 and two.shape == (2,) and two.validate(two.eval).shape == (2, 2)
    with pytest.raises(ValueError, match="'m' \\(a mass\\) must lie in \\(0.0, inf\\), got -1.0"):
        two.validate([(1.0, -1.0)])
