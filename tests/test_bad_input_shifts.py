"""Bad input to the domain shifts (issue 20). Shifts run on NumPy, so every check runs always.

Images: float, finite, in [0, 1] (within 1e-3), a batch (N, H, W, 3) where the shift draws
per image; depths finite and >= 0; seeds integers >= 0; parameters in their ranges.
"""

from __future__ import annotations

import numpy as np
import pytest

from pcal_jax import shifts
from pcal_jax.shifts import SHIFTS, apply_shift
from pcal_jax.validate import InvalidValue

IMAGES = np.random.default_rng(0).uniform(0, 1, (2, 4, 8, 3)).astype(np.float32)
DEPTHS = np.ones((2, 4, 8), np.float32)
NAN_IMAGES = np.where(IMAGES > 0.5, np.nan, IMAGES)


@pytest.mark.parametrize("call, error, message", [
    # images
    (lambda: shifts.low_light(IMAGES * 255), ValueError, r"low_light: images must be RGB in \[0, 1\], got values in .*divide by 255"),
    (lambda: shifts.gamma(NAN_IMAGES), ValueError, r"gamma: images must be finite RGB in \[0, 1\], got \d+ NaN/inf"),
    (lambda: shifts.white_balance((IMAGES * 255).astype(np.uint8)), TypeError, "white_balance: images must be float .*uint8"),
    (lambda: shifts.low_light(IMAGES[..., 0]), ValueError, r"low_light: images must be RGB \(\.\.\., 3\), got shape \(2, 4, 8\)"),
    (lambda: shifts.add_noise(IMAGES[0], 0, mode="gaussian"), ValueError, r"add_noise: images must be a batch .*\(4, 8, 3\); pass images\[None\]"),
    (lambda: SHIFTS["gamma"].apply(IMAGES[0], DEPTHS[0]), ValueError, r"shift 'gamma': images must be a batch .*images\[None\]"),
    (lambda: SHIFTS["speckle"].apply(NAN_IMAGES, DEPTHS), ValueError, "shift 'speckle': images must be finite"),
    (lambda: shifts.quantise(np.full(3, np.nan)), ValueError, "quantise: images must not hold NaN"),
    # depths
    (lambda: SHIFTS["rotation"].apply(IMAGES, -DEPTHS), ValueError, r"shift 'rotation': depths must be a range map .*negative"),
    (lambda: SHIFTS["rotation"].apply(IMAGES, np.full_like(DEPTHS, np.nan)), ValueError, "shift 'rotation': depths .* NaN"),
    (lambda: SHIFTS["gamma"].apply(IMAGES, DEPTHS[..., None]), ValueError, r"depths must be \(N, H, W\) = \(2, 4, 8\), got shape \(2, 4, 8, 1\)"),
    # seeds
    (lambda: SHIFTS["speckle"].apply(IMAGES, DEPTHS, seed=-1), InvalidValue, "shift 'speckle': seed must be an integer >= 0, got -1"),
    (lambda: SHIFTS["speckle"].apply(IMAGES, DEPTHS, seed=0.5), InvalidValue, r"seed must be an integer >= 0, got 0\.5 \(a float\)"),
    (lambda: shifts.add_noise(IMAGES, "1", mode="gaussian"), InvalidValue, r"add_noise: seed must be an integer >= 0, got '1'"),
    (lambda: shifts.rotation_matrices(2, seed=-3), InvalidValue, "rotation_matrices: seed must be an integer >= 0, got -3"),
    (lambda: shifts.rotation_angles(2.5, seed=0), InvalidValue, r"rotation_angles: n must be an integer >= 0, got 2\.5"),
    (lambda: apply_shift("gamma", {}, seed=-1), InvalidValue, "apply_shift: seed must be an integer >= 0, got -1"),
    # parameters and names
    (lambda: shifts.low_light(IMAGES, factor=2.0), InvalidValue, r"low_light: factor must lie in \[0, 1\], got 2\.0"),
    (lambda: shifts.white_balance(IMAGES, gains=(0.7, -1, 1)), InvalidValue, r"white_balance: gains\[G\] must be a finite number >= 0, got -1"),
    (lambda: shifts.gamma(IMAGES, exponent=0.0), InvalidValue, r"gamma: exponent must be a positive finite number \(> 0\), got 0\.0"),
    (lambda: shifts.add_noise(IMAGES, 0, mode="fog"), ValueError, "add_noise: unknown noise mode 'fog'; expected one of"),
    (lambda: apply_shift(3, {}), ValueError, "unknown shift 3"),
    (lambda: apply_shift("gamma", ["target"]), TypeError, "apply_shift: splits must be a mapping .*got list"),
    # the batch rotation
    (lambda: shifts.rotate_batch(IMAGES, DEPTHS, np.eye(3)), ValueError, r"rotate_batch: rotations must be \(N, 3, 3\) = \(2, 3, 3\), got shape \(3, 3\)"),
    (lambda: shifts.rotate_batch(IMAGES, DEPTHS[:1], np.eye(3)[None]), ValueError, r"rotate_batch: depths must be \(N, H, W\)"),
])
def test_shift_entries_name_the_problem(call, error, message):
    with pytest.raises(error, match=message):
        call()


def test_valid_inputs_are_unchanged_by_the_checks():
    # One panorama is fine where a shift is per pixel; NumPy seeds and lists are accepted.
    np.testing.assert_array_equal(shifts.gamma(IMAGES[0]), shifts.gamma(IMAGES)[0])
    a = SHIFTS["speckle"].apply(IMAGES, DEPTHS, seed=np.int64(3))
    b = SHIFTS["speckle"].apply(IMAGES.tolist(), DEPTHS.tolist(), seed=3)
    np.testing.assert_array_equal(a[0], b[0])
    # Rounding just past 1 is within the tolerance and behaves as 1.
    np.testing.assert_array_equal(shifts.low_light(np.minimum(IMAGES + 1e-4, 1.0001)),
                                  shifts.low_light(np.minimum(IMAGES + 1e-4, 1.0)))
