"""The adaptation configuration: one nested, frozen dataclass, and dotted overrides.

``AdaptConfig`` holds what every method shares: the optimiser and the schedule at the top,
then the synthetic views (``views.ViewConfig``), the Chamfer/normal geometry
(``losses.ChamferNormalOptions``) and Eq. 1's scene-size rule (``stretch.SceneSizeRule``).
A method's own hyper-parameters live in its registry entry (``methods``), not here.
The defaults are the official code's values except where a field's docstring line says so.

``override(config, {"views.num_views": "4", "learning_rate": 3e-4})`` returns a copy with
dotted fields replaced; strings are parsed to the field's type, so a command line can pass
them as they are (``--set views.num_views=4``), and every value is validated.
"""

from __future__ import annotations

import dataclasses
import typing
from typing import Any, Mapping, Tuple

from pcal_jax import validate
from pcal_jax.losses import ChamferNormalOptions
from pcal_jax.stretch import SceneSizeRule
from pcal_jax.views import ViewConfig

__all__ = ["AdaptConfig", "NETWORK_DTYPES", "override", "field_value", "flat_fields", "stable_identity"]


NETWORK_DTYPES = ("float32", "bfloat16")

# Fields added after results were first recorded, with the value every earlier run had. A config
# at that value hashes as it did before the field existed (``stable_identity``), so earlier
# sweeps and the shipped source network stay valid; any other value is part of the identity.
LATER_FIELDS = {"network_dtype": "float32"}


def stable_identity(fields: Mapping[str, Any]) -> dict:
    """``fields`` (a config as a dict) without the ``LATER_FIELDS`` that hold their old value."""
    return {k: v for k, v in fields.items() if not (k in LATER_FIELDS and v == LATER_FIELDS[k])}


@dataclasses.dataclass(frozen=True)
class AdaptConfig:
    """What every method's adaptation shares.

    learning_rate, weight_decay: Adam with L2 weight decay added to the gradient (PyTorch's
      ``Adam(weight_decay=...)``, the official optimiser).
    batch_size: target images per step; each brings its synthetic views along.
    epochs: passes over the adaptation images of a scene.
    views, geometry, scene_size: see ``ViewConfig``, ``ChamferNormalOptions``, ``SceneSizeRule``.
    remat_network: memory, not maths: recompute the network's elementwise activations in the
      backward pass (``jax.checkpoint``, convolution outputs saved). Same values, less memory.
    network_dtype: what the network computes in during a step: ``"float32"`` (the official
      code), or ``"bfloat16"``, mixed precision: parameters, BatchNorm statistics, optimiser
      state, gradients and every loss stay float32; the network's inputs and weights are cast to
      bfloat16 inside the step and its outputs back to float32 (for bf16 matrix units: AMX,
      tensor cores). Evaluation (``adapt.make_predict``) stays float32.
    """

    learning_rate: float = 1e-5
    weight_decay: float = 1e-4
    batch_size: int = 4
    epochs: int = 1
    views: ViewConfig = ViewConfig()
    geometry: ChamferNormalOptions = ChamferNormalOptions()
    scene_size: SceneSizeRule = SceneSizeRule()
    remat_network: bool = False
    network_dtype: str = "float32"

    def __post_init__(self):
        """Types and ranges of every field (``validate``): InvalidValue naming the field and value."""
        validate.number("AdaptConfig.learning_rate", self.learning_rate, low=0)  # 0 freezes the network (diagnostics)
        validate.number("AdaptConfig.weight_decay", self.weight_decay, low=0)
        validate.number("AdaptConfig.batch_size", self.batch_size, integer=True, positive=True)
        validate.number("AdaptConfig.epochs", self.epochs, integer=True, positive=True)
        validate.flag("AdaptConfig.remat_network", self.remat_network)
        validate.one_of("AdaptConfig.network_dtype", self.network_dtype, NETWORK_DTYPES)
        for name, kind in (("views", ViewConfig), ("geometry", ChamferNormalOptions), ("scene_size", SceneSizeRule)):
            if not isinstance(getattr(self, name), kind):
                raise TypeError(f"AdaptConfig.{name} must be a {kind.__name__}, got {getattr(self, name)!r}")

    def replace(self, **changes) -> "AdaptConfig":
        """A copy with top-level fields replaced (``override`` for dotted names)."""
        return dataclasses.replace(self, **changes)


def _field_types(cls) -> Mapping[str, Any]:
    return typing.get_type_hints(cls)


def _parse(text: str, kind: Any, where: str) -> Any:
    """``text`` as a value of type ``kind`` (bool, int, float, str or a tuple of ints)."""
    try:
        if kind is bool:
            lowered = text.strip().lower()
            if lowered not in ("true", "false", "1", "0"):
                raise ValueError
            return lowered in ("true", "1")
        if kind is int:
            return int(text)
        if kind is float:
            return float(text)
        if typing.get_origin(kind) is tuple:
            return tuple(int(part) for part in text.strip("()[] ").split(",") if part.strip())
    except ValueError:
        raise ValueError(f"{where}: cannot read {text!r} as {getattr(kind, '__name__', kind)}") from None
    return text


def override(config: Any, changes: Mapping[str, Any]) -> Any:
    """``config`` (a frozen dataclass) with dotted fields replaced, e.g. ``{"views.num_views": 4}``.

    Strings are parsed to the field's annotated type; an int is accepted for a float field.
    Unknown names raise a ``KeyError`` listing the valid ones; the dataclasses' own checks
    validate the values.
    """
    nested: dict = {}
    top: dict = {}
    types = _field_types(type(config))
    for name, value in changes.items():
        head, _, rest = name.partition(".")
        if head not in types:
            valid = ", ".join(flat_fields(config))
            raise KeyError(f"{type(config).__name__} has no field {name!r}; valid: {valid}")
        if rest:
            if not dataclasses.is_dataclass(getattr(config, head)):
                raise KeyError(f"{type(config).__name__}.{head} has no sub-fields (got {name!r})")
            nested.setdefault(head, {})[rest] = value
            continue
        if dataclasses.is_dataclass(getattr(config, head)):
            raise KeyError(f"{type(config).__name__}.{head} is a group; set one of its fields, e.g. {head}.<field>")
        kind = types[head]
        if isinstance(value, str) and kind is not str:
            value = _parse(value, kind, f"{type(config).__name__}.{head}")
        elif kind is float and isinstance(value, int) and not isinstance(value, bool):
            value = float(value)
        top[head] = value
    for head, sub in nested.items():
        top[head] = override(getattr(config, head), sub)
    return dataclasses.replace(config, **top)


def field_value(config: Any, name: str) -> Any:
    """The value of the dotted field ``name`` of a (nested) config dataclass, e.g.
    ``field_value(config, "views.num_views")``; the reading counterpart of ``override``, and like
    it, an unknown name raises a ``KeyError`` listing the valid ones."""
    value = config
    for part in name.split("."):
        if not dataclasses.is_dataclass(value) or part not in {f.name for f in dataclasses.fields(value)}:
            raise KeyError(f"{type(config).__name__} has no field {name!r}; valid: {', '.join(flat_fields(config))}")
        value = getattr(value, part)
    return value


def flat_fields(config: Any, prefix: str = "") -> Tuple[str, ...]:
    """Every settable dotted field name of a (nested) config dataclass."""
    names = []
    for field in dataclasses.fields(config):
        value = getattr(config, field.name)
        if dataclasses.is_dataclass(value):
            names.extend(flat_fields(value, f"{prefix}{field.name}."))
        else:
            names.append(prefix + field.name)
    return tuple(names)
