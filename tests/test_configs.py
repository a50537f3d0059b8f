"""Presets and the nested config: the paper preset is the official code's setting, field by field."""

import dataclasses

import pytest

from experiments.configs import PRESETS, VARIANTS, get_config
from pcal_jax.config import AdaptConfig, field_value, flat_fields, override
from pcal_jax.methods import METHODS

# The official code's values (82magnolia/panoramic-depth-calibration: configs/*.ini, trainer.py,
# train_utils.py), by our dotted field name. "all" = every pixel of the panorama.
OFFICIAL = {
    "learning_rate": 1e-5,                 # [Training] learning_rate
    "weight_decay": 1e-4,                  # [Training] weight_decay
    "batch_size": 4,                       # [Training] batch_size
    "epochs": 1,                           # [Training] epochs
    "views.num_views": 10,                 # N_aug (paper §3.2)
    "views.max_translation": 0.5,          # synth_max_trans [0.5, 0.5, 0.5]
    "views.splat_max_depth": 20.0,         # render weight exp(-2 d / 20)
    "views.fill_holes": False,             # render() leaves holes black
    "views.per_loss": True,                # synth_view_loss and normal_loss each render their own pose
    "geometry.num_points": "all",          # knn_points over the whole cloud
    "geometry.num_neighbors": 15,          # nn_size = 15
    "geometry.max_sq_dist": 0.5,           # nn_dists < 0.5
    "geometry.chunk": None,                # memory only, no official counterpart
    "geometry.scale_invariant": False,     # metric losses
    "scene_size.low": 0.1,                 # log_thres_low
    "scene_size.high": 0.9,                # log_thres_high
    "scene_size.sigma": 0.8,               # k_list = [0.64, 0.8, 1, 1.25, 1.5625]
    "scene_size.log_depth": True,          # avg_log = log(depth).mean()
    "remat_network": None,                 # memory only
    "network_dtype": "float32",            # the official code trains in float32
}
# Where the paper preset departs, on purpose, and why (docs/decisions.md).
PAPER_DEPARTURES = {
    "geometry.num_points": "M = 4096 points drawn by solid angle instead of all 131 072 pixels (cost)",
}


def _value(config, dotted):
    for part in dotted.split("."):
        config = getattr(config, part)
    return config


def test_official_table_names_every_field():
    assert set(OFFICIAL) == set(flat_fields(AdaptConfig()))


def test_paper_preset_is_the_official_setting():
    paper = get_config("paper").adapt
    differing = {name for name, value in OFFICIAL.items() if value is not None and _value(paper, name) != value}
    assert differing == set(PAPER_DEPARTURES), differing


def test_library_defaults_are_the_official_values_where_one_exists():
    defaults = AdaptConfig()
    for name, value in OFFICIAL.items():
        if value in (None, "all") or name.startswith("scene_size."):
            continue  # scene-size defaults are the paper text's (1 m / 2.5 m on mean range)
        assert _value(defaults, name) == value, name


def test_every_preset_builds_and_names_known_methods():
    for name in PRESETS:
        config = get_config(name)
        # Registry methods, and variants of one (a base in the registry, fields AdaptConfig has).
        assert set(config.methods) <= set(METHODS) | set(VARIANTS)
    for variant in VARIANTS.values():
        assert variant.base in METHODS and variant.adapt_config(AdaptConfig()) != AdaptConfig()
        assert dataclasses.asdict(config)["adapt"]["views"]["num_views"] == config.adapt.views.num_views
    with pytest.raises(KeyError, match="valid presets"):
        get_config("huge")


def test_field_value_reads_what_override_writes():
    config = override(AdaptConfig(), {"views.num_views": 4, "scene_size.low": 0.5, "learning_rate": 3e-4})
    assert [field_value(config, n) for n in ("views.num_views", "scene_size.low", "learning_rate")] == [4, 0.5, 3e-4]
    for name in flat_fields(config):  # every settable name reads back
        field_value(config, name)
    for bad in ("view.num_views", "views.num_view", "learning_rate.x"):
        with pytest.raises(KeyError, match=rf"AdaptConfig has no field '{bad}'; valid: .*views.num_views"):
            field_value(config, bad)


def test_override_parses_and_validates_dotted_fields():
    config = override(AdaptConfig(), {"views.num_views": "4", "learning_rate": 3, "scene_size.log_depth": "true",
                                      "geometry.max_sq_dist": "0.25"})
    assert config.views.num_views == 4 and config.learning_rate == 3.0 and isinstance(config.learning_rate, float)
    assert config.scene_size.log_depth is True and config.geometry.max_sq_dist == 0.25
    assert AdaptConfig().views.num_views == 10  # frozen: the original is untouched
    with pytest.raises(KeyError, match="valid: .*views.num_views"):
        override(AdaptConfig(), {"view.num_views": 4})
    with pytest.raises(ValueError, match="cannot read"):
        override(AdaptConfig(), {"batch_size": "two"})
    with pytest.raises(ValueError, match="low < high"):
        override(AdaptConfig(), {"scene_size.low": 3.0})
    with pytest.raises(ValueError, match="> 0"):
        AdaptConfig(batch_size=0)
    with pytest.raises(TypeError, match="finite"):
        AdaptConfig(learning_rate=float("nan"))


@pytest.mark.parametrize("change, message", [
    ({"methods": ("ours", "nope")}, "unknown 'nope'"),
    ({"shifts": ("fog",)}, "unknown 'fog'"),
    ({"protocols": ("weekly",)}, "unknown 'weekly'"),
    ({"methods": ("ours", "ours")}, "more than once"),
    ({"seeds": (0, -1)}, "non-negative integers"),
    ({"data_seeds": ()}, "non-negative integers"),
    ({"seeds": (0, 0)}, "more than once"),
])
def test_sweep_config_validates_its_names_and_seeds(change, message):
    with pytest.raises(ValueError, match=message):
        get_config("smoke").replace(**change)


def test_a_field_added_later_keeps_earlier_hashes_at_its_old_value():
    """config.json and the sweep's hash leave out network_dtype at float32 (the value of every run
    before the field existed), so earlier result folders stay valid; bfloat16 is recorded."""
    from pcal_jax import io

    config = get_config("default")
    fields = config.to_dict()
    assert "network_dtype" not in fields["adapt"]
    mixed = config.replace(adapt=config.adapt.replace(network_dtype="bfloat16"))
    assert mixed.to_dict()["adapt"]["network_dtype"] == "bfloat16"
    assert io.config_hash(mixed.to_dict()) != io.config_hash(fields)
