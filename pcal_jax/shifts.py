"""The ten domain shifts of the paper (supplementary §B.1.1), as a registry.

``SHIFTS[name]`` is a :class:`Shift` keyed by the ``shift`` column of
``paper/depth_tables.csv``; ``apply_shift(name, splits, *, seed)`` returns the shift's split
(``target``, ``large`` or ``small``) with the shift applied. Every shift is deterministic
given ``seed``; image i's randomness depends only on ``(seed, i)``.

Photometric shifts follow the official code (``utils.synthetic_mod_color``): the image is
first what a camera delivers, ``q = round(255 · clip(I, 0, 1))`` (uint8), then

* low_light:     ``q' = ⌊0.75 q⌋``            (official ``q // synth_const``, synth_const = 1 / 0.75)
* white_balance: ``q'_c = min(255, ⌊255 · ((q_c / 255) · g_c)⌋)``, g = (0.7, 0.9, 0.8)
* gamma:         ``q' = ⌊255 · (q / 255) ** 1.5⌋``
* noise (speckle var 0.06, gaussian_noise var 0.005, salt_pepper amount 0.005):
  ``x = 2 q / 255 − 1`` (the image mapped to [−1, 1]),
  ``y = skimage.util.random_noise(x, mode, rng=…, clip=True, var= / amount=)``,
  ``q' = ⌊255 (y + 1) / 2⌋``. The variance therefore means what it meant in the official
  code: it is in [−1, 1] units (4× the variance in [0, 1] units). As there, skimage clips
  to [−1, 1] when x has a negative value and to [0, 1] otherwise, and salt-and-pepper
  replaces single channel values (with −1 / 1, i.e. 0 / 255).

and the shifted image is ``q' / 255`` (float32). Depth is untouched by photometric shifts.

* rotation: one random rotation per panorama, yaw ~ U(−π, π), pitch, roll ~ U(−π/8, π/8),
  ``R = sphere.rotation_matrix(yaw, pitch, roll)``; image ``sphere.rotate(I, R)`` (bilinear)
  and ground truth ``sphere.rotate(D, R, mode="nearest")`` (so holes are not blended with
  valid ranges; ranges are invariant under rotation about the centre).
* dataset_shift, large_scene, small_scene: the ``target``, ``large``, ``small`` splits as is.
"""

from __future__ import annotations

import dataclasses
from typing import Callable, Mapping, Tuple

import jax
import jax.numpy as jnp
import numpy as np
from skimage.util import random_noise

from pcal_jax import sphere, validate

__all__ = [
    "Shift",
    "SHIFTS",
    "SHIFT_NAMES",
    "apply_shift",
    "quantise",
    "low_light",
    "white_balance",
    "gamma",
    "add_noise",
    "rotation_angles",
    "rotation_matrices",
    "rotate_batch",
]

LOW_LIGHT_FACTOR = 0.75
WHITE_BALANCE_GAINS = (0.7, 0.9, 0.8)
GAMMA = 1.5
SPECKLE_VAR = 0.06
GAUSSIAN_VAR = 0.005
SALT_PEPPER_AMOUNT = 0.005
MAX_PITCH_ROLL = np.pi / 8


def _image_rng(seed: int, index: int) -> np.random.Generator:
    # Image i's stream depends on (seed, i) only: a subset of a batch gets the same noise.
    return np.random.default_rng(np.random.SeedSequence(int(seed), spawn_key=(int(index),)))


# skimage.util.random_noise's modes.
NOISE_MODES = ("gaussian", "localvar", "poisson", "salt", "pepper", "s&p", "speckle")


def _check_images(images, where: str = "shift", *, batch: bool = True) -> np.ndarray:
    """Images as NumPy: (N, H, W, 3) when ``batch`` else (..., 3), floating point, finite and in
    [0, 1] (within ``sphere.IMAGE_RANGE_TOLERANCE``); else an error naming ``where`` and the problem.
    Shifts run on NumPy arrays, so the value checks always run (there is no jit here)."""
    images = np.asarray(images)
    if batch and (images.ndim != 4 or images.shape[-1] != 3):
        hint = "; pass images[None] for one panorama" if images.ndim == 3 and images.shape[-1] == 3 else ""
        raise ValueError(f"{where}: images must be a batch of RGB panoramas (N, H, W, 3), got shape {images.shape}{hint}")
    if not batch and (images.ndim < 1 or images.shape[-1] != 3):
        raise ValueError(f"{where}: images must be RGB (..., 3), got shape {images.shape}")
    if not np.issubdtype(images.dtype, np.floating):
        raise TypeError(f"{where}: images must be float in [0, 1], got dtype {images.dtype}")
    sphere._check_image_values(where, "images", images)
    return images


def quantise(images) -> np.ndarray:
    """Float images in [0, 1] -> uint8 ``round(255 · clip(I, 0, 1))``, a camera's 8-bit output.

    Values outside [0, 1] are clipped (a camera saturates); NaN is refused (ValueError).
    """
    if np.isnan(np.asarray(images, dtype=np.float64)).any():
        raise ValueError("quantise: images must not hold NaN")
    return np.round(np.clip(np.asarray(images, dtype=np.float64), 0.0, 1.0) * 255.0).astype(np.uint8)


def _to_float(q: np.ndarray) -> np.ndarray:
    return q.astype(np.float32) / np.float32(255.0)


def low_light(images, *, factor: float = LOW_LIGHT_FACTOR) -> np.ndarray:
    """``⌊factor · q⌋ / 255`` of float images (..., 3) -> float32, same shape.

    Checked: images float, finite, in [0, 1]; ``factor`` a number in [0, 1] (above 1 the
    official uint8 arithmetic would wrap around).
    """
    _check_images(images, "low_light", batch=False)
    validate.number("low_light: factor", factor, low=0, high=1)  # > 1 would wrap the uint8
    q = quantise(images).astype(np.float64)
    return _to_float(np.floor(q * factor).astype(np.uint8))


def white_balance(images, *, gains: Tuple[float, float, float] = WHITE_BALANCE_GAINS) -> np.ndarray:
    """Per-channel ``min(255, ⌊255 · ((q_c / 255) · g_c)⌋) / 255`` -> float32, same shape.

    Identical to the official code for gains ≤ 1 (the paper's); for gains > 1 we clip at 255
    where the official uint8 cast would wrap around. Checked: images float, finite, in [0, 1];
    three gains, each a finite number >= 0.
    """
    _check_images(images, "white_balance", batch=False)
    gains = np.asarray(gains)
    if gains.shape != (3,):
        raise ValueError(f"white_balance gains must be 3 numbers (R, G, B), got shape {gains.shape}")
    for channel, gain in zip("RGB", gains.tolist()):
        validate.number(f"white_balance: gains[{channel}]", gain, low=0)
    q = quantise(images).astype(np.float64)
    gains = gains.astype(np.float64)
    out = np.floor(((q / 255.0) * gains) * 255.0)
    return _to_float(np.minimum(out, 255.0).astype(np.uint8))


def gamma(images, *, exponent: float = GAMMA) -> np.ndarray:
    """``⌊255 · (q / 255) ** exponent⌋ / 255`` -> float32, same shape.

    Checked: images float, finite, in [0, 1]; ``exponent`` a finite number > 0.
    """
    _check_images(images, "gamma", batch=False)
    validate.number("gamma: exponent", exponent, positive=True)
    q = quantise(images).astype(np.float64)
    return _to_float(np.floor(((q / 255.0) ** exponent) * 255.0).astype(np.uint8))


def add_noise(images, seed: int, *, mode: str, **params) -> np.ndarray:
    """skimage ``random_noise`` on images mapped to [−1, 1], the official way -> float32 (N, H, W, 3).

    Args:
      images: (N, H, W, 3) float in [0, 1] (quantised to uint8 first).
      seed: image i draws from ``SeedSequence(seed, spawn_key=(i,))``.
      mode: a ``random_noise`` mode (``"speckle"``, ``"gaussian"``, ``"s&p"``, ...).
      params: ``var=`` / ``amount=`` ... passed on.

    Checked: images as ``Shift.apply``'s, ``seed`` an integer >= 0, ``mode`` one of ``NOISE_MODES``.
    """
    images = _check_images(images, "add_noise")
    validate.seed("add_noise: seed", seed)
    if mode not in NOISE_MODES:
        raise ValueError(f"add_noise: unknown noise mode {mode!r}; expected one of {NOISE_MODES}")
    q = quantise(images)
    out = np.empty_like(q)
    for i in range(len(q)):
        x = 2.0 * (q[i].astype(np.float64) / 255.0) - 1.0
        y = random_noise(x, mode=mode, rng=_image_rng(seed, i), clip=True, **params)
        out[i] = (((y + 1.0) / 2.0) * 255.0).astype(np.uint8)
    return _to_float(out)


def rotation_angles(n: int, *, seed: int) -> np.ndarray:
    """(n, 3) float32 (yaw, pitch, roll): yaw ~ U(−π, π), pitch, roll ~ U(−π/8, π/8), image i from (seed, i).

    Checked: ``n`` and ``seed`` integers >= 0."""
    validate.number("rotation_angles: n", n, integer=True, low=0)
    validate.seed("rotation_angles: seed", seed)
    angles = np.zeros((n, 3), dtype=np.float64)
    for i in range(n):
        rng = _image_rng(seed, i)
        angles[i] = [rng.uniform(-np.pi, np.pi), rng.uniform(-MAX_PITCH_ROLL, MAX_PITCH_ROLL),
                     rng.uniform(-MAX_PITCH_ROLL, MAX_PITCH_ROLL)]
    return angles.astype(np.float32)


def rotation_matrices(n: int, *, seed: int) -> np.ndarray:
    """(n, 3, 3) float32 camera orientations of the rotation shift (``sphere.rotation_matrix``).

    Checked: ``n`` and ``seed`` integers >= 0."""
    validate.number("rotation_matrices: n", n, integer=True, low=0)
    validate.seed("rotation_matrices: seed", seed)
    a = rotation_angles(n, seed=seed)
    return np.asarray(sphere.rotation_matrix(a[:, 0], a[:, 1], a[:, 2]), dtype=np.float32)


def _rotate_one(image, depth, rotation):
    return sphere.rotate(image, rotation), sphere.rotate(depth, rotation, mode="nearest")


def rotate_batch(images, depths, rotations):
    """Rotate (N, H, W, 3) images bilinearly and (N, H, W) depths nearest by (N, 3, 3) rotations.

    Shapes and dtypes are checked always (under jit too); values are not (``Shift.apply``
    checks them before its jitted call).
    """
    images_shape, depths_shape, rotations_shape = (tuple(np.shape(x)) for x in (images, depths, rotations))
    if len(images_shape) != 4 or images_shape[-1] != 3:
        raise ValueError(f"rotate_batch: images must be (N, H, W, 3), got shape {images_shape}")
    if depths_shape != images_shape[:3]:
        raise ValueError(f"rotate_batch: depths must be (N, H, W) = {images_shape[:3]}, got shape {depths_shape}")
    if rotations_shape != (images_shape[0], 3, 3):
        raise ValueError(f"rotate_batch: rotations must be (N, 3, 3) = {(images_shape[0], 3, 3)}, "
                         f"got shape {rotations_shape}")
    return jax.vmap(_rotate_one)(images, depths, rotations)


_rotate_batch_jit = jax.jit(rotate_batch)


def _rotation_shift(images, depths, seed):
    rotations = rotation_matrices(len(images), seed=seed)
    out_images, out_depths = _rotate_batch_jit(jnp.asarray(images, jnp.float32), jnp.asarray(depths, jnp.float32),
                                               jnp.asarray(rotations))
    return np.asarray(out_images), np.asarray(out_depths)


@dataclasses.dataclass(frozen=True)
class Shift:
    """One domain shift: its name (the paper tables' ``shift``), the split it applies to,
    and ``apply(images, depths, *, seed) -> (images, depths)`` on NumPy batches."""

    name: str
    split: str
    description: str
    fn: Callable[[np.ndarray, np.ndarray, int], Tuple[np.ndarray, np.ndarray]]

    def apply(self, images, depths, *, seed: int = 0) -> Tuple[np.ndarray, np.ndarray]:
        """Shift a batch: images (N, H, W, 3) float in [0, 1], depths (N, H, W) -> float32 arrays, same shapes.

        Checked (always: NumPy, no jit): the shapes, images float, finite and in [0, 1], depths
        finite and >= 0 (0 marks an invalid pixel), ``seed`` an integer >= 0.
        """
        where = f"shift {self.name!r}"
        images = _check_images(images, where)
        depths = np.asarray(depths)
        if depths.shape != images.shape[:3]:
            raise ValueError(f"{where}: depths must be (N, H, W) = {images.shape[:3]}, got shape {depths.shape}")
        sphere._check_range_values(where, "depths", depths)
        validate.seed(f"{where}: seed", seed)
        out_images, out_depths = self.fn(images, depths, int(seed))
        return np.asarray(out_images, dtype=np.float32), np.asarray(out_depths, dtype=np.float32)


def _photometric(transform):
    return lambda images, depths, seed: (transform(images), depths)


def _noise(mode, **params):
    return lambda images, depths, seed: (add_noise(images, seed, mode=mode, **params), depths)


def _identity(images, depths, seed):
    return images, depths


SHIFTS: Mapping[str, Shift] = {
    s.name: s
    for s in (
        Shift("dataset_shift", "target", "the target domain as is", _identity),
        Shift("low_light", "target", f"q -> floor({LOW_LIGHT_FACTOR} q)", _photometric(low_light)),
        Shift("white_balance", "target", f"per-channel gains {WHITE_BALANCE_GAINS}", _photometric(white_balance)),
        Shift("gamma", "target", f"(q / 255) ** {GAMMA}", _photometric(gamma)),
        Shift("speckle", "target", f"speckle noise, var {SPECKLE_VAR} on [-1, 1]", _noise("speckle", var=SPECKLE_VAR)),
        Shift("gaussian_noise", "target", f"gaussian noise, var {GAUSSIAN_VAR} on [-1, 1]",
              _noise("gaussian", var=GAUSSIAN_VAR)),
        Shift("salt_pepper", "target", f"salt and pepper, amount {SALT_PEPPER_AMOUNT}",
              _noise("s&p", amount=SALT_PEPPER_AMOUNT)),
        Shift("large_scene", "large", "large halls (target style)", _identity),
        Shift("small_scene", "small", "small rooms (target style)", _identity),
        Shift("rotation", "target", "yaw U(-pi, pi), pitch/roll U(-pi/8, pi/8) on image and depth", _rotation_shift),
    )
}
SHIFT_NAMES = tuple(SHIFTS)


def apply_shift(name: str, splits, *, seed: int = 0):
    """The shift's split, shifted -> ``Split`` named ``"<split>:<shift>"``.

    Args:
      name: a key of ``SHIFTS``.
      splits: mapping of split name -> ``pcal_jax.data.Split`` (as ``load_splits`` returns).
      seed: the shift's randomness (noise, rotations).
    """
    if not isinstance(name, str) or name not in SHIFTS:
        raise ValueError(f"unknown shift {name!r}; expected one of {SHIFT_NAMES}")
    if not isinstance(splits, Mapping):
        raise TypeError(f"apply_shift: splits must be a mapping of split name -> Split, got {type(splits).__name__}")
    validate.seed("apply_shift: seed", seed)
    shift = SHIFTS[name]
    if shift.split not in splits:
        raise KeyError(f"shift {name!r} needs the {shift.split!r} split, which is not in the given splits ({sorted(splits)})")
    base = splits[shift.split]
    images, depths = shift.apply(base.images, base.depths, seed=seed)
    return base.replace(name=f"{base.name}:{name}", images=images, depths=depths)
