"""The library behind the recipes: config validation, builders, collectors, logging, policy loading.

Each recipe in ``recipes/`` is a thin hydra script over these; a user composing the components in
another pipeline can call them with an OmegaConf config of the same shape
(``recipes/maddpg_cbf.yaml``).
"""

from safe_torchrl.training.builders import (PPO_LOG_PROB, base_env, build_actor, build_imitation, build_ppo_actor,
                                            env_factory, load_policy, make_ddpg_loss, make_env)
from safe_torchrl.training.collectors import batch_frames, make_collector
from safe_torchrl.training.config import (ALGORITHMS, RETIRED, SAFETY, SCHEMA, intervention_penalty, make_scenario,
                                          refuse_renamed_overrides, refuse_unknown_keys, register_schema, require,
                                          require_intervention_penalty, require_positive_ints, route_assist,
                                          shield_kwargs, target_hold, trained_with_ppo, upgrade_config,
                                          validate_action_chain, validate_config, validate_shared)
from safe_torchrl.training.recipe_check import RecipeCheck
from safe_torchrl.training.run_logger import RunLogger

__all__ = ["ALGORITHMS", "PPO_LOG_PROB", "RETIRED", "SAFETY", "SCHEMA", "RecipeCheck", "RunLogger",
           "base_env", "batch_frames", "build_actor", "build_imitation", "build_ppo_actor", "make_ddpg_loss", "env_factory", "intervention_penalty",
           "load_policy", "make_collector", "make_env", "make_scenario", "refuse_renamed_overrides",
           "refuse_unknown_keys", "register_schema", "require", "require_intervention_penalty", "require_positive_ints",
           "route_assist", "shield_kwargs", "target_hold", "trained_with_ppo", "upgrade_config", "validate_config",
           "validate_shared", "validate_action_chain"]
