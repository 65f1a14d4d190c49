"""The training config: unknown, missing, mistyped and out-of-range options named."""
from __future__ import annotations

import pytest
from conftest import tiny_config
from omegaconf import OmegaConf

from torchrl_prd.training import ConfigError, validate_config
from torchrl_prd.training.schema import COMAAlgorithmConfig, PRDAlgorithmConfig


@pytest.mark.parametrize(
    "overrides,message",
    [
        (["+algorithm.gae_lamda=0.9"],
         "unknown option algorithm.gae_lamda; did you mean algorithm.gae_lambda"),
        (["+optim.lr=0.1"], "unknown option optim.lr; valid: optim.actor_lr, optim.critic_lr"),
        (["algorithm=coma", "+algorithm.mode=shared"],
         "algorithm.mode is an option of the PRD family"),
        (["+algorithm.target_update_tau=0.01"],
         "algorithm.target_update_tau is an option of the COMA family"),
        (["~optim.actor_lr"], "missing option(s): optim.actor_lr"),
        (["model.prd_critic.qk_norm=maybe"],
         "model.prd_critic.qk_norm must be true or false, got 'maybe'"),
        (["model.prd_critic.normalizer=softmaxx"],
         "model.prd_critic.normalizer='softmaxx' must be one of ['softmax', 'entmax15'"),
        (["model.prd_critic.null_floor=0.5"],
         "model.prd_critic.null_floor=0.5 must be in [0, 0.5)"),
        (["algorithm.relevance_threshold.relative=1.5"],
         "algorithm.relevance_threshold.relative=1.5 must lie in [0, 1]"),
        (["algorithm.relevance.width=0"], "algorithm.relevance.width=0 must be > 0"),
        (["algorithm=coma", "algorithm.target_update_tau=null"],
         "algorithm.target_update_tau must be a number, got None"),
        (["algorithm=coma", "algorithm.minibatches=2"],
         "algorithm.minibatches=2 must be 1 for algorithm.loss=coma"),
    ],
)
def test_unknown_missing_or_mistyped_options_are_named(overrides, message):
    with pytest.raises(ConfigError) as err:
        validate_config(tiny_config(*overrides))
    assert message in str(err.value) and "\n" not in str(err.value)


@pytest.mark.parametrize("algorithm,schema", [("prd_ac", PRDAlgorithmConfig),
                                              ("coma", COMAAlgorithmConfig)])
def test_a_checked_config_is_typed_by_its_familys_schema(algorithm, schema):
    cfg = validate_config(tiny_config(f"algorithm={algorithm}", "algorithm.gamma=1"))
    assert OmegaConf.get_type(cfg.algorithm) is schema
    assert type(cfg.algorithm.gamma) is float  # the schema's type, not the override's


def test_the_critic_section_mirrors_the_critic_constructor():
    """model.prd_critic is passed to PRDCriticNet as keyword arguments: every option must be
    one of its parameters, with the same default where the recipe keeps the library's."""
    import dataclasses
    import inspect

    from torchrl_prd.modules import PRDCriticNet
    from torchrl_prd.training.schema import PRDCriticConfig

    parameters = inspect.signature(PRDCriticNet).parameters
    recipe = tiny_config().model.prd_critic
    for field in dataclasses.fields(PRDCriticConfig):
        assert field.name in parameters, field.name
        if field.name != "embed_dim":  # the tiny config narrows the networks
            assert recipe[field.name] == parameters[field.name].default, field.name


def test_the_optim_section_mirrors_the_updater_constructor():
    """optim holds ActorCriticUpdater's keyword arguments at the library's defaults, so a loop
    written from the README and the example update alike."""
    import dataclasses
    import inspect

    from torchrl_prd import ActorCriticUpdater
    from torchrl_prd.training.schema import OptimConfig

    parameters = inspect.signature(ActorCriticUpdater).parameters
    cfg = tiny_config()
    for field in dataclasses.fields(OptimConfig):
        assert cfg.optim[field.name] == parameters[field.name].default, field.name
    # the algorithm's update schedule, at the updater's defaults too
    for name in ("epochs", "minibatches", "critic_minibatch_episodes"):
        assert cfg.algorithm[name] == parameters[name].default, name


def test_the_attention_keeps_its_sixteen_critic_steps():
    """4 critic-only steps per batch serve the action test and the baselines; the attention
    loses with them (docs/results.md, "Four critic steps per batch"), so its algorithms keep
    16, as does the learned effect, measured with 16 only."""
    steps = {name: tiny_config(f"algorithm={name}").algorithm.critic_minibatch_episodes
             for name in ("prd_ac", "shared_ac", "greedy_ac", "mappo", "prd_ac_attention",
                          "prd_soft_ac", "prd_ac_effect")}
    assert steps == {"prd_ac": 8, "shared_ac": 8, "greedy_ac": 8, "mappo": 8,
                     "prd_ac_attention": 2, "prd_soft_ac": 2, "prd_ac_effect": 2}


def test_the_relevance_section_mirrors_the_estimator_constructor():
    """algorithm.relevance (less its estimator's name) holds the estimators' keyword arguments
    at the library's defaults: ActionTestRelevance's, and ActionEffectRelevance's (its network
    and fit under ``effect``, ``fit_lr`` for ``lr``)."""
    import dataclasses
    import inspect

    from torchrl_prd.modules.action_effect import ActionEffectRelevance
    from torchrl_prd.modules.relevance import ActionTestRelevance, RELEVANCE_ESTIMATORS
    from torchrl_prd.training.schema import ActionEffectConfig, RelevanceConfig

    test = inspect.signature(ActionTestRelevance).parameters
    effect = inspect.signature(ActionEffectRelevance).parameters
    recipe = tiny_config().algorithm.relevance
    for field in dataclasses.fields(RelevanceConfig):
        if field.name not in ("estimator", "effect"):
            assert recipe[field.name] == test[field.name].default, field.name
    for name in ("smoothing", "min_action_variance", "alpha", "hold"):
        assert recipe[name] == effect[name].default, name
    for field in dataclasses.fields(ActionEffectConfig):
        argument = {"fit_lr": "lr"}.get(field.name, field.name)
        assert recipe.effect[field.name] == effect[argument].default, field.name
    assert set(RELEVANCE_ESTIMATORS) == {"attention", "action_test", "action_effect"}


def test_an_unknown_relevance_estimator_is_named():
    with pytest.raises(ConfigError, match="algorithm.relevance.estimator"):
        validate_config(tiny_config("algorithm.relevance.estimator=attn"))
