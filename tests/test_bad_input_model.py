"""Bad input to the network's public entries (issue 20): make_model, init_variables, UNet.apply.

Shapes and dtypes are refused always (at trace time, so under jit too); the values of the
images (finite, in [0, 1]) only on eager calls — under jit a NaN pixel gives NaN depth, the
documented behaviour, tested here too.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcal_jax import model as M
from pcal_jax.model import MODEL_PRESETS, init_variables, make_model
from pcal_jax.validate import InvalidValue


@pytest.fixture(scope="module")
def smoke():
    model = make_model("smoke")
    return model, init_variables(model, jax.random.key(0))


def images(shape=(2, 16, 32, 3), dtype=jnp.float32):
    return jax.random.uniform(jax.random.key(1), shape).astype(dtype)


@pytest.mark.parametrize("x, error, message", [
    (images((16, 32, 3)), ValueError, r"images must be a batch \(B, H, W, 3\), got one panorama of shape "
                                      r"\(16, 32, 3\); pass images\[None\]"),
    (images((1, 2, 16, 32, 3)), ValueError, r"images must be a batch \(B, H, W, 3\), got shape \(1, 2, 16, 32, 3\)"),
    (images((2, 16, 32, 1)), ValueError, r"images must be a batch \(B, H, W, 3\), got shape \(2, 16, 32, 1\)"),
    (images(dtype=jnp.uint8), TypeError, "images must be float in \\[0, 1\\], got dtype uint8"),
    (images((1, 18, 32, 3)), ValueError, "image size 18x32 is not divisible by 2\\*\\*levels = 4"),
    (images().at[1, 2, 3, 0].set(jnp.nan), ValueError, r"images must be finite .*1 NaN/inf .*first at index \(1, 2, 3, 0\)"),
    (images() * 255, ValueError, r"images must be RGB in \[0, 1\], got values in \[.*\] \(an 8-bit image\? divide by 255\)"),
    (images() - 0.5, ValueError, r"images must be RGB in \[0, 1\]"),
])
def test_apply_names_the_bad_images(smoke, x, error, message):
    model, variables = smoke
    with pytest.raises(error, match=message):
        model.apply(variables, x, train=False)


def test_shape_checks_hold_under_jit_and_value_checks_are_eager_only(smoke):
    model, variables = smoke
    predict = jax.jit(lambda x: model.apply(variables, x, train=False))
    with pytest.raises(ValueError, match="one panorama of shape"):
        predict(images((16, 32, 3)))
    # Documented: under jit the values are not checked; a NaN pixel reaches the output.
    depth = predict(images().at[0, 0, 0, 0].set(jnp.nan))
    assert bool(jnp.isnan(depth[0]).any())


def test_valid_inputs_pass_the_eager_checks():
    # The checks UNet.__call__ runs first (an eager call of the whole network costs ~15 s of
    # op-by-op dispatch here; the probes ran it): a NumPy batch with interpolation rounding
    # just past 1 (within the 1e-3 tolerance) passes and comes back as a jax array, unchanged.
    x = np.clip(np.asarray(images()) * (1 + 1e-6), 0.0, 1.0 + 1e-6)
    checked = M._check_images(x, MODEL_PRESETS["smoke"])
    assert isinstance(checked, jax.Array)
    np.testing.assert_array_equal(np.asarray(checked), x)
    assert M._check_images(jnp.asarray(x, jnp.bfloat16), MODEL_PRESETS["smoke"]).dtype == jnp.bfloat16


@pytest.mark.parametrize("call, error, message", [
    (lambda m: init_variables("smoke", jax.random.key(0)), TypeError, "model must be a UNet .*got str"),
    (lambda m: init_variables(m, jax.random.key(0), height=15), InvalidValue,
     r"init_variables: height must be a multiple of 2\*\*levels = 4 .*got 15"),
    (lambda m: init_variables(m, jax.random.key(0), width=0), InvalidValue,
     r"init_variables: width must be a positive integer .*got 0"),
    (lambda m: init_variables(m, jax.random.key(0), height="16"), InvalidValue,
     r"init_variables: height must be a positive integer .*got '16' \(a str\)"),
    (lambda m: make_model(3), TypeError, "make_model takes a ModelConfig or a preset name, got int"),
    (lambda m: make_model("huge"), KeyError, "unknown model preset 'huge'"),
])
def test_construction_entries_name_the_bad_argument(smoke, call, error, message):
    with pytest.raises(error, match=message):
        call(smoke[0])
