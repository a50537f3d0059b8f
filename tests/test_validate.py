"""The one scalar-check helper (``pcal_jax.validate``) and the configs that use it (issue 20).

Every config dataclass — ``AdaptConfig``, ``ViewConfig``, ``ChamferNormalOptions``,
``SceneSizeRule``, ``ModelConfig`` — validates its fields in ``__post_init__`` through
``validate.number`` / ``validate.flag``, so a bad ``--set`` fails at parse time with the
class, the field and the value in the message.
"""

from __future__ import annotations

import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.pretrain import TrainConfig
from pcal_jax import validate
from pcal_jax.adapt import apply_network, trainable_leaves
from pcal_jax.config import AdaptConfig, override
from pcal_jax.data.splits import DataConfig
from pcal_jax.losses import ChamferNormalOptions
from pcal_jax.model import MODEL_PRESETS, ModelConfig
from pcal_jax.stretch import SceneSizeRule
from pcal_jax.tasks.localization.pipeline import LocalizationConfig
from pcal_jax.validate import InvalidValue
from pcal_jax.views import ViewConfig

# --------------------------------------------------------------------------- the helper


@pytest.mark.parametrize("value, options, message", [
    (2.5, dict(integer=True, low=0), "x must be an integer >= 0, got 2.5 (a float)"),
    (True, dict(integer=True, positive=True), "x must be a positive integer (> 0), got True (a bool)"),
    (np.bool_(False), dict(), "x must be a finite number, got np.False_ (a bool)"),
    ("3", dict(), "x must be a finite number, got '3' (a str)"),
    (None, dict(), "x must be a finite number, got None (a NoneType)"),
    (1j, dict(), "x must be a finite number, got 1j (a complex)"),
    (np.ones(2), dict(), "x must be a finite number, got array([1., 1.]) (a ndarray)"),
    (float("nan"), dict(finite=False), "x must be a number, got nan (must not be NaN)"),
    (float("inf"), dict(low=0), "x must be a finite number >= 0, got inf (must be finite)"),
    (0, dict(positive=True), "x must be a positive finite number (> 0), got 0"),
    (-1, dict(low=0), "x must be a finite number >= 0, got -1"),
    (1.0, dict(low=0, high=1, high_open=True), "x must lie in [0, 1), got 1.0"),
    (0.0, dict(low=0, high=1, low_open=True, high_open=True), "x must lie in (0, 1), got 0.0"),
    (5, dict(integer=True, high=4), "x must be an integer <= 4, got 5"),
])
def test_number_rejects_with_a_message_naming_label_rule_and_value(value, options, message):
    with pytest.raises(InvalidValue) as info:
        validate.number("x", value, **options)
    assert str(info.value) == message


def test_number_accepts_and_returns_python_and_numpy_scalars():
    assert validate.number("x", 3, integer=True, positive=True) == 3
    got = validate.number("x", np.int64(3), integer=True)
    assert got == 3 and type(got) is int  # a NumPy integer comes back as int (hashable, JSON-able)
    assert validate.number("x", np.float32(0.5), low=0, high=1) == np.float32(0.5)
    assert validate.number("x", float("inf"), finite=False, positive=True) == float("inf")
    assert validate.number("x", 0, low=0) == 0 and validate.number("x", -7.5) == -7.5
    assert validate.flag("x", True) is True and validate.flag("x", np.bool_(False)) is False
    assert validate.seed("x", 0) == 0


def test_invalid_value_is_both_value_and_type_error():
    # One class for both mistakes, so callers that caught either before keep catching it.
    for catch in (ValueError, TypeError):
        with pytest.raises(catch):
            validate.number("x", "a")
        with pytest.raises(catch):
            validate.number("x", -1, low=0)


@pytest.mark.parametrize("bad", [1, 0, "yes", None, 1.0])
def test_flag_rejects_everything_but_a_bool(bad):
    with pytest.raises(InvalidValue, match=rf"^x must be True or False, got {re.escape(repr(bad))}$"):
        validate.flag("x", bad)


def test_seed_rejects_negative_and_non_integer_seeds():
    for bad, shown in ((-1, "-1"), (0.5, "0.5 \\(a float\\)"), ("1", "'1' \\(a str\\)"), (True, "True")):
        with pytest.raises(InvalidValue, match=f"^s must be an integer >= 0, got {shown}"):
            validate.seed("s", bad)


def test_a_traced_value_is_named_as_such_under_jit():
    # The checks read Python scalars: a traced argument cannot be one, and the message says so.
    with pytest.raises(InvalidValue, match="k must be a positive integer .*known when tracing.*traced value"):
        jax.jit(lambda k: validate.number("k", k, integer=True, positive=True))(3)
    # Static values are checked the same under jit as eagerly.
    with pytest.raises(InvalidValue, match="k must be a positive integer"):
        jax.jit(lambda x: x * validate.number("k", 0, integer=True, positive=True))(jnp.ones(()))


# --------------------------------------------------------------------------- the configs


@pytest.mark.parametrize("make, message", [
    (lambda: AdaptConfig(learning_rate="1e-4"), r"AdaptConfig\.learning_rate must be a finite number >= 0, got '1e-4'"),
    (lambda: AdaptConfig(learning_rate=-1e-2), r"AdaptConfig\.learning_rate must be a finite number >= 0, got -0\.01"),
    (lambda: AdaptConfig(weight_decay=float("inf")), r"AdaptConfig\.weight_decay .*got inf"),
    (lambda: AdaptConfig(epochs=1.0), r"AdaptConfig\.epochs must be a positive integer .*got 1\.0"),
    (lambda: AdaptConfig(remat_network=1), r"AdaptConfig\.remat_network must be True or False, got 1"),
    (lambda: AdaptConfig(network_dtype="float16"), r"AdaptConfig\.network_dtype must be one of 'float32', 'bfloat16', got 'float16'"),
    (lambda: TrainConfig(network_dtype="fp16"), r"TrainConfig\.network_dtype must be one of 'float32', 'bfloat16', got 'fp16'"),
    (lambda: apply_network(None, {}, np.zeros((1, 16, 32, 3)), dtype="half"), r"apply_network: dtype must be one of 'float32', 'bfloat16', got 'half'"),
    (lambda: trainable_leaves({}, "bn_afine"), r"trainable_leaves: updates must be one of 'all', 'bn_affine', 'bn_stats', 'none', got 'bn_afine'"),
    (lambda: TrainConfig(loss="mse"), r"TrainConfig\.loss must be one of 'l1', 'berhu', got 'mse'"),
    (lambda: TrainConfig(model="giant"), r"TrainConfig\.model must be one of 'default', 'paper', 'smoke', got 'giant'"),
    (lambda: DataConfig(source_style="baroque"), r"DataConfig\.source_style must be one of .*'source'.*, got 'baroque'"),
    (lambda: LocalizationConfig(retrieval="vlad"), r"LocalizationConfig\.retrieval must be one of .*, got 'vlad'"),
    (lambda: ViewConfig(splat_max_depth=0.0), r"ViewConfig\.splat_max_depth must be a positive .*got 0\.0"),
    (lambda: ViewConfig(max_translation=-0.1), r"ViewConfig\.max_translation must be a finite number >= 0, got -0\.1"),
    (lambda: ChamferNormalOptions(num_neighbors=2), r"ChamferNormalOptions\.num_neighbors must be an integer >= 3, got 2"),
    (lambda: ChamferNormalOptions(chunk=np.float64(8)), r"ChamferNormalOptions\.chunk must be a positive integer"),
    (lambda: SceneSizeRule(sigma=1.5), r"SceneSizeRule\.sigma must lie in \(0, 1\), got 1\.5"),
    (lambda: SceneSizeRule(low="1"), r"SceneSizeRule\.low must be a number, got '1'"),
    (lambda: ModelConfig(features=(8.5,), bottleneck=16), r"ModelConfig\.features\[0\] must be a positive integer .*got 8\.5"),
    (lambda: ModelConfig(features="ab"), r"ModelConfig\.features must be a tuple of positive integers, got 'ab'"),
    (lambda: ModelConfig(features=()), r"ModelConfig\.features must be a non-empty tuple"),
    (lambda: ModelConfig(bottleneck="1024"), r"ModelConfig\.bottleneck must be a positive integer .*got '1024'"),
    (lambda: ModelConfig(convs_per_block=0), r"ModelConfig\.convs_per_block must be a positive integer .*got 0"),
    (lambda: ModelConfig(bottleneck_blocks=1.5), r"ModelConfig\.bottleneck_blocks must be a positive integer .*got 1\.5"),
    (lambda: ModelConfig(bn_momentum=1.0), r"ModelConfig\.bn_momentum must lie in \[0, 1\), got 1\.0"),
    (lambda: ModelConfig(bn_momentum="0.9"), r"ModelConfig\.bn_momentum must be a number in \[0, 1\), got '0\.9'"),
    (lambda: ModelConfig(bn_epsilon=-1e-5), r"ModelConfig\.bn_epsilon must be a positive finite number .*got -1e-05"),
    (lambda: ModelConfig(depth_bias_init=float("nan")), r"ModelConfig\.depth_bias_init .*got nan \(must not be NaN\)"),
    (lambda: ModelConfig(resolution=(16,)), r"ModelConfig\.resolution must be \(height, width\), got \(16,\)"),
    (lambda: ModelConfig(features=(8,), bottleneck=16, resolution=(-16, 32)), r"ModelConfig\.resolution\[0\] .*got -16"),
    (lambda: ModelConfig.from_dict({**MODEL_PRESETS["smoke"].to_dict(), "bn_epsilon": None}),
     r"ModelConfig\.bn_epsilon .*got None"),
])
def test_configs_name_class_field_and_value(make, message):
    with pytest.raises(InvalidValue, match=message):
        make()


def test_valid_configs_are_unchanged_by_the_checks():
    cfg = ModelConfig(features=[4, 8], bottleneck=16, resolution=[16, 32])  # JSON lists become tuples of int
    assert cfg == MODEL_PRESETS["smoke"] and hash(cfg) == hash(MODEL_PRESETS["smoke"])
    numpy_features = ModelConfig(features=tuple(np.array([4, 8])), bottleneck=16, resolution=(16, 32))
    assert type(numpy_features.features[0]) is int and numpy_features == cfg
    assert ChamferNormalOptions(max_sq_dist=float("inf")).max_sq_dist == float("inf")  # inf: no outlier cut
    assert SceneSizeRule(low=float("-inf")).low == float("-inf")  # never small
    assert AdaptConfig(learning_rate=0.0).learning_rate == 0.0  # frozen network (diagnostics)


@pytest.mark.parametrize("name, text, message", [
    ("learning_rate", "-1e-2", r"AdaptConfig\.learning_rate must be a finite number >= 0, got -0\.01"),
    ("views.splat_max_depth", "0", r"ViewConfig\.splat_max_depth must be a positive"),
    ("geometry.num_neighbors", "2", r"ChamferNormalOptions\.num_neighbors must be an integer >= 3, got 2"),
    ("scene_size.sigma", "1.5", r"SceneSizeRule\.sigma must lie in \(0, 1\), got 1\.5"),
])
def test_set_fails_at_parse_time_with_the_field_name(name, text, message):
    with pytest.raises(InvalidValue, match=message):
        override(AdaptConfig(), {name: text})
