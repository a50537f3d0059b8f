"""Conventions of ``pcal_jax.losses`` (dm_pix-style API test) and a jit/vmap/grad run of every loss."""

import dataclasses
import inspect
import re

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcal_jax import losses, sphere, warp

# The public classes: the options of a loss (a frozen dataclass) and its result (a NamedTuple).
CLASSES = {"ChamferNormalOptions", "ChamferNormal"}
PUBLIC = sorted(set(losses.__all__) - CLASSES)  # the functions
RANDOM = {"chamfer_normal_loss", "mask_loss", "drop_patches"}
RNG_NAMES = re.compile(r"^(rng|prng|seed|random|prng_key|rng_key|.*_key|key_.*)$")


def _ours(obj):
    """Defined in the losses package (its modules), not imported into it from elsewhere."""
    return getattr(obj, "__module__", "").startswith(losses.__name__ + ".")


def test_all_lists_exactly_the_public_functions_and_classes():
    exported = {name for name, obj in vars(losses).items()
                if not name.startswith("_") and (inspect.isfunction(obj) or inspect.isclass(obj)) and _ours(obj)}
    assert exported == set(losses.__all__)
    assert len(losses.__all__) == len(set(losses.__all__))
    assert {name for name in losses.__all__ if inspect.isclass(getattr(losses, name))} == CLASSES
    assert all(inspect.isfunction(getattr(losses, name)) for name in PUBLIC)
    # Nothing a submodule defines as public is left out of the package's list, except the
    # shared input checks and reductions of ``losses.common``.
    helpers = {"check_depth", "check_image", "check_mask", "check_pose", "depth_of", "predict_depths", "masked_mean"}
    for module in (losses.common, losses.stretch, losses.chamfer, losses.consistency, losses.domain):
        public = {name for name, obj in vars(module).items() if not name.startswith("_")
                  and (inspect.isfunction(obj) or inspect.isclass(obj)) and obj.__module__ == module.__name__}
        assert public - helpers <= set(losses.__all__), (module.__name__, public - helpers - set(losses.__all__))


def test_the_options_are_a_frozen_hashable_dataclass_with_documented_defaults():
    cls = losses.ChamferNormalOptions
    assert dataclasses.is_dataclass(cls) and cls.__dataclass_params__.frozen
    default = cls()
    assert hash(default) == hash(cls()) and default == cls()  # a jit static argument
    doc = inspect.getdoc(cls)
    for field in dataclasses.fields(cls):
        assert field.default is not dataclasses.MISSING, f"{field.name} needs a default"
        assert re.search(rf"^{field.name}:", doc, re.M), f"ChamferNormalOptions.{field.name} undocumented"
    # The loss takes them as one keyword-only argument, the class instance as its default.
    param = inspect.signature(losses.chamfer_normal_loss).parameters["options"]
    assert param.kind is inspect.Parameter.KEYWORD_ONLY and param.default == default


def test_the_result_is_a_named_tuple_of_the_two_terms():
    cls = losses.ChamferNormal
    assert issubclass(cls, tuple) and cls._fields == ("chamfer", "normal")
    assert inspect.getdoc(cls)
    assert inspect.signature(losses.chamfer_normal_loss).return_annotation in (cls, "ChamferNormal")


@pytest.mark.parametrize("name", PUBLIC)
def test_randomness_is_an_explicit_first_key(name):
    params = list(inspect.signature(getattr(losses, name)).parameters.values())
    assert not [p.name for p in params if RNG_NAMES.match(p.name)], "randomness must come in as `key`"
    has_key = any(p.name == "key" for p in params)
    assert has_key == (name in RANDOM)
    if has_key:
        assert params[0].name == "key" and params[0].kind is inspect.Parameter.POSITIONAL_OR_KEYWORD


@pytest.mark.parametrize("name", PUBLIC)
def test_optional_arguments_are_keyword_only(name):
    for p in inspect.signature(getattr(losses, name)).parameters.values():
        assert p.kind is not inspect.Parameter.VAR_POSITIONAL, f"{name} takes *{p.name}"
        if p.default is not inspect.Parameter.empty:
            assert p.kind is inspect.Parameter.KEYWORD_ONLY, f"{name}: optional {p.name} must be keyword-only"


@pytest.mark.parametrize("name", PUBLIC)
def test_docstring_documents_every_argument_with_shapes(name):
    fn = getattr(losses, name)
    doc = inspect.getdoc(fn)
    assert doc and len(doc.splitlines()[0]) > 10, f"{name} needs a summary line"
    assert "Returns:" in doc and "Args:" in doc
    args = doc.split("Args:")[1].split("Returns:")[0]
    for p in inspect.signature(fn).parameters.values():
        if p.kind is inspect.Parameter.VAR_KEYWORD:
            continue
        assert re.search(rf"^\s+(\w+, )*{p.name}(, \w+)*:", args, re.M), f"{name}: argument {p.name} undocumented"
    # Shapes: every array argument says its shape, and the result is a shape too.
    assert re.search(r"\((H, W|\.\.\.|N|h, w|3)", args), f"{name}: no shapes in Args"
    assert re.search(r"\(\)|\(\d|\(H, W", doc.split("Returns:")[1]), f"{name}: no shape in Returns"


# ------------------------------------------------ every loss: jit + vmap + grad, no retrace

H, W, B = 16, 32, 2


def net(params, image):
    """A tiny differentiable "network": depth in (0.5, ∞) and a 2-channel feature map."""
    u = sphere.pixel_lonlat(*image.shape[:2])[0]
    x = image @ params["w"] + params["b"] + params["c"] * jnp.roll(image[..., 1], 1, axis=1) + 0.2 * jnp.sin(u)
    return 0.5 + 3.0 * jax.nn.softplus(x), jnp.tanh(image @ params["f"])


PARAMS = {"w": jnp.array([0.6, -0.4, 0.3]), "b": jnp.array(0.2), "c": jnp.array(0.5), "f": jnp.ones((3, 2)) * 0.3}
GEOMETRY = losses.ChamferNormalOptions(num_points=128, num_neighbors=8)


def geometry_inputs(p, s):
    depth = net(p, s["image"])[0]
    view_depth = net(p, s["view_image"])[0]
    return depth, view_depth, s["view_valid"], s["rotation"], s["translation"]


CASES = {
    "masked_rmse": lambda p, s, k: losses.masked_rmse(net(p, s["image"])[0], s["gt"], s["gt"] > 0),
    "gt_loss": lambda p, s, k: losses.gt_loss(net(p, s["image"])[0], s["gt"]),
    "stretch_loss": lambda p, s, k: losses.stretch_loss(
        net(p, s["image"])[0] * s["scale"], s["image"], lambda im: net(PARAMS, im)[0]),
    "chamfer_normal_loss": lambda p, s, k: sum(losses.chamfer_normal_loss(k, *geometry_inputs(p, s), options=GEOMETRY)),
    # N = 2 views of the sample at once: the view itself and the same view mirrored in yaw.
    "chamfer_normal_loss/views": lambda p, s, k: sum(jnp.sum(v) for v in losses.chamfer_normal_loss(
        k, net(p, s["image"])[0], jnp.stack([net(p, s["view_image"])[0], net(p, s["view_image"][:, ::-1])[0]]),
        jnp.stack([s["view_valid"], s["view_valid"][:, ::-1]]), jnp.stack([s["rotation"], s["rotation"].T]),
        jnp.stack([s["translation"], -s["translation"]]), options=GEOMETRY)),
    "flip_loss": lambda p, s, k: losses.flip_loss(net(p, s["image"])[0], s["image"], lambda im: net(p, im)),
    "mask_loss": lambda p, s, k: losses.mask_loss(k, net(p, s["image"])[0], s["image"], lambda im: net(p, im)[0]),
    "photometric_loss": lambda p, s, k: losses.photometric_loss(
        net(p, s["view_image"])[0], s["image"], s["view_image"], s["view_valid"], s["rotation"], s["translation"]),
    "pseudo_label_loss": lambda p, s, k: losses.pseudo_label_loss(
        net(p, s["image"])[0], s["image"], lambda im: net(p, im)),
    "t2net_loss": lambda p, s, k: losses.t2net_loss(
        net(p, s["image"])[0], s["image"], s["source_image"], s["gt"], lambda im: net(p, im)),
    "crdoco_loss": lambda p, s, k: losses.crdoco_loss(
        net(p, s["image"])[0], s["image"], s["source_image"], s["gt"], lambda im: net(p, im)),
    "feature_consistency_loss": lambda p, s, k: losses.feature_consistency_loss(
        net(p, s["image"])[1], s["image"], s["source_image"], s["gt"], lambda im: net(p, im)),
}
# Exercised through stretch_loss / mask_loss. Case names are "function" or "function/variant".
NOT_A_LOSS = {"stretch_targets", "drop_patches"}


def _function(case_name):
    return case_name.split("/")[0]


def make_batch(seed):
    keys = jax.random.split(jax.random.PRNGKey(seed), 6)
    image = jax.random.uniform(keys[0], (B, H, W, 3))
    gt = jax.random.uniform(keys[1], (B, H, W), minval=0.5, maxval=4.0)
    gt = jnp.where(jax.random.uniform(keys[2], (B, H, W)) > 0.1, gt, 0.0)
    rotation, translation = jax.vmap(warp.sample_relative_pose)(jax.random.split(keys[3], B))
    # Views made by the library's own forward splatting, as the method makes them.
    view_image, _, view_valid = jax.vmap(warp.synthesize_view)(image, gt + (gt == 0), rotation, translation)
    return {
        "image": image,
        "gt": gt,
        "source_image": jax.random.uniform(keys[4], (B, H, W, 3)),
        "view_image": view_image,
        "view_valid": view_valid,
        "rotation": rotation,
        "translation": translation,
        # One sample far outside [δ1, δ2] (stretch active), one inside (inactive).
        "scale": jnp.array([3.0, 0.45]),
    }


def test_every_loss_has_a_case():
    assert {_function(name) for name in CASES} | NOT_A_LOSS | CLASSES == set(losses.__all__)
    assert not NOT_A_LOSS & {_function(name) for name in CASES}


@pytest.fixture(scope="module")
def batches():
    make = jax.jit(make_batch, static_argnums=0)
    return make(0), make(1)


@pytest.mark.parametrize("name", sorted(CASES))
def test_loss_is_finite_under_jit_vmap_and_grad_without_retracing(name, batches):
    case = CASES[name]
    chex.clear_trace_counter()  # the counter is keyed by code location, shared by the parameters

    @jax.jit
    @chex.assert_max_traces(n=1)
    def run(params, batch, keys):
        batched = lambda p: jnp.mean(jax.vmap(lambda s, k: case(p, s, k))(batch, keys))
        return jax.value_and_grad(batched)(params)

    keys_a = jax.random.split(jax.random.PRNGKey(10), B)
    keys_b = jax.random.split(jax.random.PRNGKey(11), B)
    first = run(PARAMS, batches[0], keys_a)
    second = run(PARAMS, batches[1], keys_b)  # new values and keys: no retrace
    for value, grad in (first, second):
        leaves = jax.tree_util.tree_leaves(grad)
        assert np.isfinite(float(value))
        assert all(np.isfinite(np.asarray(g)).all() for g in leaves)
        assert max(float(jnp.abs(g).max()) for g in leaves) > 0, "no gradient reaches the network"
    # The key matters for the random losses, and only for them.
    third = run(PARAMS, batches[0], keys_b)
    assert (float(first[0]) != float(third[0])) == (_function(name) in RANDOM)
