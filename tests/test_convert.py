"""Pano3D weight import: a PyTorch UNet of Pano3D's layout and ours give the same depth.

The reference network is ``experiments.bench.torch_unet`` (built from Pano3D's construction
rules; the bench times the same module), at the smoke preset's width, with random weights and
BatchNorm statistics so that no layer is an identity. Both run in eval mode on the same images.
"""

from __future__ import annotations

import subprocess
import sys
import types
from pathlib import Path

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

torch = pytest.importorskip("torch")

from experiments.bench import torch_unet  # noqa: E402  (needs torch)
from pcal_jax import convert  # noqa: E402
from pcal_jax.checkpoint import ArchitectureMismatchError, load_checkpoint  # noqa: E402
from pcal_jax.model import MODEL_PRESETS, make_model  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
SMOKE = MODEL_PRESETS["smoke"]
H, W = 16, 32


# --------------------------------------------------------------------------- the PyTorch reference


def reference_network(seed=0):
    """The PyTorch reference with random weights and BatchNorm statistics, in eval mode."""
    torch.manual_seed(seed)
    net = torch_unet.randomize_batch_norm(torch_unet.torch_unet(SMOKE))
    with torch.no_grad():
        # The last decoder features vary little around their mean at init: amplify them so the
        # depth varies across the image (std ~0.1 m), and shift it to stay above the final ReLU.
        net.pred.conv.weight.mul_(30.0)
        net.pred.conv.bias.fill_(-3.0)
    return net.eval()


@pytest.fixture(scope="module")
def setup():
    net = reference_network()
    images = np.random.default_rng(0).uniform(size=(2, H, W, 3)).astype(np.float32)
    with torch.no_grad():
        expected = net(torch.from_numpy(images).permute(0, 3, 1, 2)).numpy()
    model = make_model(SMOKE)

    @jax.jit
    @chex.assert_max_traces(n=1)
    def predict(variables, images):
        return model.apply(variables, images, train=False)

    return dict(net=net, images=images, expected=expected, predict=predict)


def assert_same_depth(setup, variables):
    got = np.asarray(setup["predict"](jax.tree_util.tree_map(jnp.asarray, variables), setup["images"]))
    assert got.shape == setup["expected"].shape == (2, H, W)
    assert (setup["expected"] > 0).mean() > 0.5 and setup["expected"].std() > 0.05  # a comparison that can fail
    np.testing.assert_allclose(got, setup["expected"], rtol=1e-4, atol=1e-5)


# --------------------------------------------------------------------------- import


def test_reference_has_pano3d_key_names(setup):
    keys = list(setup["net"].state_dict())
    assert "enc.enc_block4.enc4_0.conv.weight" in keys
    assert "enc.enc_block8.enc8_1.activation.bn.running_var" in keys
    assert "bottleneck.bottleneck1.activation.bn.num_batches_tracked" in keys
    assert "up.up8.1.weight" in keys and "dec.dec_block4.dec4_1.conv.bias" in keys
    assert "down.down4.filter" in keys and "pred.conv.bias" in keys


def test_state_dict_import_gives_the_same_depth(setup):
    variables, config, report = convert.import_pano3d_state_dict(setup["net"].state_dict())
    assert config == SMOKE and report["preset"] == "smoke"
    assert report["filters_checked"] == 2 and report["prefix"] == ""
    assert len(report["dropped"]) == 10  # num_batches_tracked of the 10 BatchNorms (4 enc, 2 bottleneck, 4 dec)
    assert_same_depth(setup, variables)


def test_prefixed_numpy_state_dict(setup):
    wrapped = {f"module.{k}": v.numpy() for k, v in setup["net"].state_dict().items()}
    variables, config, report = convert.import_pano3d_state_dict(wrapped)
    assert report["prefix"] == "module." and config == SMOKE
    assert_same_depth(setup, variables)  # and no retrace: same shapes as the previous import


def test_blur_filter_is_checked(setup):
    state = dict(setup["net"].state_dict())
    state["down.down8.filter"] = state["down.down8.filter"] * 1.1
    with pytest.raises(convert.ConversionError, match="down.down8.filter is not the fixed blur"):
        convert.import_pano3d_state_dict(state)


def test_missing_unexpected_and_misshaped_keys_are_named(setup):
    state = dict(setup["net"].state_dict())
    missing = dict(state)
    del missing["dec.dec_block8.dec8_1.activation.bn.running_mean"]
    with pytest.raises(ArchitectureMismatchError, match="batch_stats/dec/dec_block8/dec8_1/activation/bn/mean"):
        convert.import_pano3d_state_dict(missing)
    extra = dict(state, **{"head.fc.weight": torch.zeros(3, 4)})
    with pytest.raises(convert.ConversionError, match="head.fc.weight"):
        convert.import_pano3d_state_dict(extra)
    with pytest.raises(convert.ConversionError, match="not a Pano3D UNet"):
        convert.import_pano3d_state_dict({"fc.weight": torch.zeros(2, 2)})
    with pytest.raises(ArchitectureMismatchError, match="checkpoint|state dict"):
        convert.import_pano3d_state_dict(state, config=MODEL_PRESETS["default"])


# --------------------------------------------------------------------------- files and the CLI


def _save_as_foreign_module(net, path, module_name="moai_not_installed_unet"):
    """torch.save the whole module as if its classes came from a package that is not installed."""
    classes = {type(m) for m in net.modules() if type(m).__module__ == torch_unet.__name__}
    fake = types.ModuleType(module_name)
    originals = {c: c.__module__ for c in classes}
    sys.modules[module_name] = fake
    try:
        for c in classes:
            c.__module__ = module_name
            setattr(fake, c.__qualname__, c)
        torch.save(net, path)
    finally:
        for c, module in originals.items():
            c.__module__ = module
        del sys.modules[module_name]


def test_cli_converts_a_state_dict_file(setup, tmp_path):
    source, out = tmp_path / "unet.pth", tmp_path / "unet.msgpack"
    torch.save(setup["net"].state_dict(), source)
    result = subprocess.run([sys.executable, "-m", "pcal_jax.convert", str(source), str(out)], cwd=REPO,
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 0, result.stderr
    assert "preset smoke" in result.stdout
    checkpoint = load_checkpoint(out, config=SMOKE)
    assert checkpoint.metadata["source"]["file"] == "unet.pth" and not checkpoint.metadata["source"]["trust_pickle"]
    assert_same_depth(setup, checkpoint.variables)


def test_pickled_module_needs_trust_pickle(setup, tmp_path, capsys):
    source, out = tmp_path / "release.pth", tmp_path / "release.msgpack"
    _save_as_foreign_module(setup["net"], source)
    assert convert.main([str(source), str(out)]) == 1
    err = capsys.readouterr().err
    assert "pickled Python object" in err and "--trust-pickle" in err and "release.pth" in err
    assert not out.exists()
    assert convert.main([str(source), str(out), "--trust-pickle", "--preset", "smoke"]) == 0
    checkpoint = load_checkpoint(out, config=SMOKE)
    assert checkpoint.metadata["source"]["trust_pickle"] and checkpoint.metadata["preset"] == "smoke"
    assert_same_depth(setup, checkpoint.variables)


def test_cli_errors(tmp_path, capsys):
    assert convert.main([str(tmp_path / "none.pth"), str(tmp_path / "x.msgpack")]) == 1
    assert "no such checkpoint" in capsys.readouterr().err
    bad = tmp_path / "bad.pth"
    torch.save({"fc.weight": torch.zeros(2, 2)}, bad)
    assert convert.main([str(bad), str(tmp_path / "x.msgpack")]) == 1
    assert "not a Pano3D UNet" in capsys.readouterr().err
