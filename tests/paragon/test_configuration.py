import math

import pytest

from paragon.configuration_paragon import REMOVED_SWITCHES, ParagonConfig
from paragon.recipe import load_recipe


def test_defaults_are_the_shipped_model_the_pretrain_recipe_trains():
    c = ParagonConfig()
    assert load_recipe("pretrain").model == {} and load_recipe("pretrain").model_config() == c
    assert (c.struct_dim, c.mpnn_layers) == (64, 5)
    assert (c.num_slots, c.slot_iters, c.attn_heads, c.recovery_weight) == (4, 3, 8, 10.0)
    assert (c.num_particles, c.gnn_iters, c.particle_dim, c.particle_init_std) == (16, 4, 64, 0.2)
    assert c.effective_eval_particles == 100
    assert (c.alpha_train, c.alpha_eval, c.crop_padding) == (0.5, 1.0, 12)
    assert c.sigma == pytest.approx(0.06 * 2)  # 0.06 of a workspace spanning 2 normalised units
    assert c.logit_scale_init == pytest.approx(math.log(1 / 0.07))
    assert c.soft_parsing and c.particles and c.resampling
    assert c.subject_supervision and c.reference_supervision and c.relation_supervision
    assert c.relation_factor and c.between_factor and c.free_space and c.anchored_decoder


def test_the_paper_recipe_is_the_papers_configuration():
    c = load_recipe("paper").model_config()
    assert (c.num_particles, c.effective_eval_particles, c.gnn_iters, c.particle_dim) == (100, 100, 16, 128)
    assert not (c.subject_supervision or c.reference_supervision or c.relation_supervision)
    assert c.phrase_weight == 0 and c.relation_factor_weight == 0
    assert not (c.relation_factor or c.between_factor or c.free_space or c.anchored_decoder or c.subject_slot)
    assert not (c.eval_exclude_subject or c.eval_close_duplicates) and c.free_space_sampling == 0
    assert (c.alpha_train, c.alpha_eval, c.sigma) == (0.5, 1.0, pytest.approx(0.12))


@pytest.mark.parametrize(
    "changes",
    [
        {"num_particles": 0},
        {"alpha_train": 1.5},
        {"sigma": 0.0},
        {"text_encoder": "bert"},
        {"struct_dim": 30, "attn_heads": 8},
        {"crop_cnn_channels": ()},
        {"eval_particles": -1},
        {"free_space_temperature": 0.0},
        {"free_space_sampling": -0.1},
        {"free_space_eval_temperature": -0.001},
        {"eval_close_duplicates": True, "relation_supervision": False, "between_factor": False},  # no gates
        {
            "between_factor": True,
            "relation_factor": False,
            "relation_factor_weight": 0.0,
        },  # splits a factor that is off
        {"free_space_sampling": 0.05, "free_space": False},
        {"relation_adapter": -1},
        {"relation_adapter": 1.5},
        {"relation_factor_weight": 1.0, "relation_factor": False, "between_factor": False},  # a factor that is off
        {"relation_factor": True, "relation_factor_weight": -1.0},
    ],
)
def test_invalid_values_are_rejected(changes):
    with pytest.raises(ValueError):
        ParagonConfig(**changes)


def test_round_trip_and_derived_values():
    c = ParagonConfig(num_particles=32, crop_cnn_channels=(8, 16))
    assert ParagonConfig.from_dict(c.to_dict()) == c
    assert c.to_dict()["crop_cnn_channels"] == [8, 16]
    with pytest.raises(ValueError, match="unknown"):
        ParagonConfig.from_dict({"num_partcles": 3})
    # A checkpoint made when the weights could be tempered still loads; the setting is gone.
    assert ParagonConfig.from_dict({**c.to_dict(), "eval_weight_temperature": 0.01}) == c
    assert c.effective_particles == 32 and c.replace(particles=False).effective_particles == 1
    assert c.effective_eval_particles == 100 and c.replace(eval_particles=0).effective_eval_particles == 32
    assert c.replace(eval_particles=100, particles=False).effective_eval_particles == 1
    assert (c.alpha(True), c.alpha(False)) == (0.5, 1.0)


REMOVED = {"relation_binding": True, "scene_observation": True, "object_attention": "mha",
           "phrase_spread_weight": 0.5, "mpnn_aggr": "sum", "position_encoding": False}  # fmt: skip


@pytest.mark.parametrize("name", sorted(REMOVED))
def test_a_removed_switch_loads_at_the_value_the_model_computes_and_is_refused_by_name_otherwise(name):
    old = {**ParagonConfig().to_dict(), **REMOVED_SWITCHES, "binding_steps": 3}  # as a checkpoint of main holds them
    assert ParagonConfig.from_dict(old) == ParagonConfig()
    with pytest.raises(ValueError, match=f"model setting {name}=.* was removed"):
        ParagonConfig.from_dict({**old, name: REMOVED[name]})
