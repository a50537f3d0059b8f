"""experiments.bench: its code paths on smoke shapes — correctness only, never a timing.

What is checked against an independent truth:
* the data-parallel (sharded) step equals the single-device step (a child process with two
  virtual CPU devices, exactly as ``--sections devices`` runs it);
* the bench's *required network work* table equals the network evaluations found in the
  traced step of every method (forward convolutions of the first layer and their
  weight-gradient convolutions, read off the jaxpr);
* the profile attribution maps XLA instructions to the source functions that emitted them,
  and exclusive times of a hand-made nested trace are the hand-computed ones;
* the speed paths behind the numbers (closed-form 3×3 eigen-solver of the PCA normals,
  augmented-matmul kNN ranking) equal NumPy float64 brute force;
* the PyTorch reference UNet, loaded with the same weights, computes the Flax UNet's output
  (skipped without torch), and the bench's shifted-maxima max-pool equals the model's;
* BENCHMARKS.md updates replace only their own blocks.
"""

from __future__ import annotations

import contextlib
import functools
import gzip
import json
import os
from collections import Counter

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments import bench
from pcal_jax import native, pointcloud
from pcal_jax.model import init_variables, make_model

# ------------------------------------------------------------------- BENCHMARKS.md blocks


def test_update_keeps_everything_but_its_own_blocks():
    text = "# Benchmarks\n\nHand-written intro.\n"
    once = bench.update_benchmarks_text(text, {"default:step": "table A\n"}, order=bench.block_order())
    assert once.startswith(text.rstrip("\n"))  # the hand-written part survives byte for byte
    assert bench.BEGIN in once and bench.END in once and "table A" in once
    twice = bench.update_benchmarks_text(once + "\n## Notes after the region\n", {"paper:step": "table P\n"},
                                         order=bench.block_order())
    assert "table A" in twice and "table P" in twice and twice.endswith("## Notes after the region\n")
    assert twice.index("default:step") < twice.index("paper:step")  # canonical order
    replaced = bench.update_benchmarks_text(twice, {"default:step": "table B\n"}, order=bench.block_order())
    assert "table A" not in replaced and "table B" in replaced and "table P" in replaced
    assert replaced.count(bench.BEGIN) == 1 and replaced.count("<!-- bench:block default:step -->") == 1
    # Idempotent: the same update twice gives the same file.
    assert bench.update_benchmarks_text(replaced, {"default:step": "table B\n"}, order=bench.block_order()) == replaced
    with pytest.raises(ValueError, match="whitespace"):
        bench.update_benchmarks_text(text, {"bad key": "x"})


def test_render_step_computes_per_sample_and_overhead():
    result = {"method": "ours", "step_median_s": {"none": 2.0}, "samples": 8, "compile_s": 30.0,
              "peak_rss_mb": 1500.0, "xla_memory": {"temp_mb": 100.0}, "required_work": {"none": ["fwdbwd@2", "fwdbwd@6"]},
              "required_s": {"none": 1.6}, "logs": {"none": {"stretch_views": 0.0}}, "network_s": {"fwdbwd@2": 0.4},
              "load_before": 1.0, "load_after": 2.0}
    text = bench.render_step([result], bench._bench_presets()["smoke"])
    row = next(line for line in text.splitlines() if line.startswith("| ours"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[0] == "ours (stretch not taken)"
    assert cells[1] == "2.00 s" and cells[2] == "250 ms"  # 2 s / 8 samples
    assert cells[-1] == "1.25"  # 2.0 / 1.6
    assert cells[4] == "—" and cells[5] == "1.46 GB"  # no stepping peak measured; peak with compile


def test_running_peak_rss_forgets_what_came_before_the_reset():
    # The stepping peak must exclude the compiler's transient memory: after a reset the
    # kernel's high-water mark drops below a freed 300 MB buffer, and a new 100 MB buffer
    # shows in it again. (Skipped where /proc cannot reset the counter.)
    big = np.ones(300 * 2**20, np.uint8)
    before = bench.running_peak_rss_mb()
    del big
    if not bench.reset_peak_rss():
        pytest.skip("this kernel cannot reset the peak RSS (/proc/self/clear_refs)")
    after_reset = bench.running_peak_rss_mb()
    assert after_reset < before - 250
    small = np.ones(100 * 2**20, np.uint8)
    assert bench.running_peak_rss_mb() > after_reset + 90
    del small


def test_release_freed_heap_returns_fragmented_free_memory():
    # 200 MB of 64 kB blocks, every 16th kept alive: glibc cannot shrink its heap past the
    # kept blocks, so freeing the rest leaves the RSS where it was until malloc_trim hands the
    # free pages in between back (what the compiler's garbage looks like after a compile).
    def rss_mb():
        with open("/proc/self/status") as f:
            return int(f.read().split("VmRSS:")[1].split()[0]) / 1024

    blocks = [np.ones(64 * 1024 // 8) for _ in range(3200)]
    kept = blocks[::16]
    del blocks
    freed = rss_mb()
    if not bench.release_freed_heap():
        pytest.skip("not glibc: no malloc_trim")
    assert rss_mb() < freed - 100
    assert sum(float(b[0]) for b in kept) == len(kept)  # the live blocks are untouched


def test_step_network_scales_the_checkpoint_for_the_stretch_branch():
    # Steps are timed on the shipped source checkpoint; its stretch-branch variant must give
    # exactly half of every depth (the ReLU head is positively homogeneous) and so a small scene,
    # while the plain checkpoint's prediction is a medium one (no stretch).
    from experiments.configs import get_config
    from pcal_jax.adapt import scene_size_flags

    model = make_model("default")
    none, text_none = bench.step_network(model, "default", "none")
    half, text_half = bench.step_network(model, "default", "stretch")
    assert "checkpoint" in text_none and "stretch" in text_half
    images, _ = bench.rendered_batch(1, *model.config.resolution, style="target", seed=100)
    predict = jax.jit(lambda v, x: model.apply(v, x, train=False))
    d_none, d_half = (np.asarray(predict(v, jnp.asarray(images))) for v in (none, half))
    np.testing.assert_allclose(d_half, bench.STRETCH_DEPTH_SCALE * d_none, rtol=1e-5, atol=1e-6)
    cfg = get_config("default").adapt
    assert [bool(f) for f in scene_size_flags(jnp.asarray(d_none[0]), cfg)] == [False, False]
    assert [bool(f) for f in scene_size_flags(jnp.asarray(d_half[0]), cfg)] == [True, False]
    # No shipped checkpoint (the smoke model): random init with the branch's bias.
    _, text = bench.step_network(make_model("smoke"), "smoke", "none")
    assert "random init" in text


def test_cli_rejects_bad_arguments():
    with pytest.raises(SystemExit, match="unknown preset"):
        bench.main(["--preset", "huge", "--no-write"])
    with pytest.raises(SystemExit, match="unknown sections"):
        bench.main(["--preset", "smoke", "--sections", "speed", "--no-write"])
    with pytest.raises(SystemExit, match="unknown methods"):
        bench.main(["--preset", "smoke", "--sections", "step", "--methods", "magic", "--no-write"])


# ------------------------------------------------------------------- data parallel


def test_sharded_step_equals_single_device_step():
    # Exactly the devices section's child: ours' smoke step, batch axis over 2 virtual devices.
    flags = (os.environ.get("XLA_FLAGS", "") + " --xla_force_host_platform_device_count=2").strip()
    # The tests' persistent compilation cache (conftest) also serves the child on reruns.
    cache = {"JAX_COMPILATION_CACHE_DIR": str(jax.config.jax_compilation_cache_dir or ""),
             "JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS": "1"} if jax.config.jax_compilation_cache_dir else {}
    result = bench.run_child({"preset": "smoke", "kind": "devices", "devices": 2, "repeats": 1},
                             env={"XLA_FLAGS": flags, **cache}, timeout=300, echo=False)
    assert "error" not in result, result.get("error")
    assert result["devices"] == 2 and result["platform"] == "cpu"
    # Same loss, gradient and update up to float reassociation of the all-reduce.
    assert result["loss_rel_diff"] < 1e-5, result
    # Gradient and update: ours' discrete choices (kNN, splat) amplify last-bit differences
    # of the per-device convolutions, so allow 0.1 % of the largest gradient entry; a wrong
    # reduction across devices (a sum instead of a mean, a missing all-reduce) is off by ~100 %.
    # (No bound on the parameters themselves: Adam's first step moves each by at most ≈ lr,
    # so any bound below 2 lr would be a matter of luck on noise-level gradient entries.)
    assert result["grad_rel_diff"] < 1e-3, result


# ------------------------------------------------------------------- required network work


def _sub_jaxprs(value):
    if hasattr(value, "eqns"):
        yield value
    elif hasattr(value, "jaxpr") and hasattr(value.jaxpr, "eqns"):
        yield value.jaxpr
    elif isinstance(value, (tuple, list)):
        for item in value:
            yield from _sub_jaxprs(item)


def _first_layer_convs(jaxpr, out, *, into_conds=True):
    """Batch sizes of the first (3-channel) conv's forwards and of its kernel gradients, recursively.

    Every network evaluation runs the first conv once on its image batch (N, H, W, 3); a
    differentiated one also runs that conv's kernel gradient, a conv whose output has the
    kernel's (3, 3, 3, C) shape and whose lhs is the same image batch. ``into_conds=False``
    leaves out what runs only in a ``lax.cond`` branch (what a step may skip).
    """
    for eqn in jaxpr.eqns:
        if eqn.primitive.name == "cond" and not into_conds:
            continue
        for value in eqn.params.values():
            for sub in _sub_jaxprs(value):
                _first_layer_convs(sub, out, into_conds=into_conds)
        if eqn.primitive.name != "conv_general_dilated":
            continue
        lhs, rhs = (tuple(v.aval.shape) for v in eqn.invars)
        result = tuple(eqn.outvars[0].aval.shape)
        if rhs[:3] == (3, 3, 3) and lhs[-1] == 3:
            out["fwd"].append(lhs[0])
        elif result[:3] == (3, 3, 3) and lhs[-1] == 3:
            out["dw"].append(lhs[0])
    return out


@pytest.fixture(scope="module")
def smoke_setup():
    from pcal_jax import adapt

    preset = bench._bench_presets()["smoke"]
    model = make_model(preset.model)
    variables = init_variables(model, jax.random.PRNGKey(0))
    return preset, model, variables, adapt


@pytest.mark.parametrize("name", bench.ALL_METHODS)
def test_required_work_is_what_the_step_computes(smoke_setup, name):
    from pcal_jax.methods import get_method

    preset, model, variables, adapt = smoke_setup
    config = preset.adapt
    method = get_method(name)
    b, n = config.batch_size, config.num_views
    h, w = model.config.resolution
    batch = {"images": jnp.zeros((b, h, w, 3)), "weights": jnp.ones((b,))}
    for key in method.requires:
        batch[key] = jnp.zeros((b, h, w, 3)) if key.endswith("images") else jnp.ones((b, h, w))
    state = adapt.init_state(method, variables, config)
    step = adapt.make_adapt_step(method, model, config, compiler_options={})  # {}: nestable in make_jaxpr
    jaxpr = jax.make_jaxpr(step)(state, batch, jax.random.PRNGKey(0)).jaxpr
    found = _first_layer_convs(jaxpr, {"fwd": [], "dw": []})
    work = bench.required_work(name, b, n, pseudo_label_rotations=config.pseudo_label_rotations)
    assert Counter(found["fwd"]) == Counter(nb for _, nb in work), (name, found, work)
    assert Counter(found["dw"]) == Counter(nb for kind, nb in work if kind == "fwdbwd"), (name, found, work)
    # Without the stretch branch (a batch of mid-sized scenes), what always runs.
    always = _first_layer_convs(jaxpr, {"fwd": [], "dw": []}, into_conds=False)
    work = bench.required_work(name, b, n, pseudo_label_rotations=config.pseudo_label_rotations, stretch_taken=False)
    assert Counter(always["fwd"]) == Counter(nb for _, nb in work), (name, always, work)


# ------------------------------------------------------------------- profile attribution


def test_trace_exclusive_times_of_a_nested_trace(tmp_path):
    # One thread: outer [0, 100) holds a [10, 40) and b [50, 70); b holds c [55, 60).
    # Another thread: d [0, 30). Exclusive: outer 50, a 30, b 15, c 5, d 30 (per call, 2 calls).
    events = [{"ph": "X", "pid": 1, "tid": 1, "name": n, "ts": t, "dur": d}
              for n, t, d in (("outer", 0, 100), ("a", 10, 30), ("b", 50, 20), ("c", 55, 5))]
    events.append({"ph": "X", "pid": 1, "tid": 2, "name": "d", "ts": 0, "dur": 30})
    events.append({"ph": "i", "pid": 1, "tid": 1, "name": "instant", "ts": 5})
    path = tmp_path / "plugins" / "profile" / "run" / "host.trace.json.gz"
    path.parent.mkdir(parents=True)
    with gzip.open(path, "wt") as f:
        json.dump({"traceEvents": events}, f)
    got = bench.trace_exclusive_us(str(tmp_path), reps=2)
    assert dict(got) == {"outer": 25.0, "a": 15.0, "b": 7.5, "c": 2.5, "d": 15.0}


def test_hlo_sources_attribute_instructions_to_their_functions():
    def f(x, y):
        _, idx = pointcloud.knn(x, y, 3, chunk=16)
        return jnp.sum(idx) + jnp.sum(jnp.sin(x))

    x = jnp.ones((32, 3))
    text = jax.jit(f).lower(x, x).compile().as_text()
    sources = bench.hlo_sources(text)
    # chunk 16 < 32 queries: a lax.map, i.e. a while loop — a container, not counted itself.
    containers = bench.hlo_containers(text)
    assert containers and all(n.startswith("while") for n in containers), containers
    cats = {name: bench.categorize(stack) for name, stack in sources.items()}
    topk = [n for n in sources if any(fn.startswith("_select_neighbours") for _, fn in sources[n])]
    assert topk, "no instruction was traced back to pointcloud._select_neighbours"
    assert all(cats[n] == "kNN search" for n in topk)
    # The native grid search (a custom call) is attributed to the kNN as well.
    grid = jax.jit(lambda q, r: pointcloud.knn(q, r, 3, ref_grid=(8, 16))).lower(x, jnp.ones((128, 3)))
    grid_sources = bench.hlo_sources(grid.compile().as_text())
    calls = [n for n, stack in grid_sources.items() if any("pcal_jax/native/" in f for f, _ in stack)]
    assert bool(calls) == native.enabled()
    assert all(bench.categorize(grid_sources[n]) == "kNN search" for n in calls)
    assert bench.categorize([("/x/pcal_jax/model.py", "UNet.__call__")]) == "network (fwd + bwd)"
    assert bench.categorize([("/x/optax/_src/transform.py", "update")]) == "optimizer update"
    assert bench.categorize([("op_name:", "")]) == "unattributed (no source info)"


# ------------------------------------------------------------------- the speed paths


def _covariances(rng, n):
    out = []
    for i in range(n):
        pts = rng.normal(size=(15, 3))
        kind = i % 5
        if kind == 1:
            pts[:, 2] *= 1e-3  # a plane
        elif kind == 2:
            pts[:, 1:] *= 1e-2  # nearly a line
        elif kind == 3:
            pts[:, 2] = 0.0  # an exact plane: λ_min = 0
        elif kind == 4:
            pts *= 1e-3  # a tiny patch (covariance ~1e-6)
        q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
        pts = pts @ q.T + rng.normal(size=3)
        c = pts - pts.mean(0)
        out.append(c.T @ c / len(pts))
    return np.asarray(out, np.float32)


def test_closed_form_eigh_matches_numpy_float64():
    rng = np.random.default_rng(0)
    cov = _covariances(rng, 200)
    @jax.jit
    @chex.assert_max_traces(n=1)
    def eig(c):
        return jax.vmap(pointcloud._eigh_3x3)(c)

    w, v = (np.asarray(a) for a in eig(jnp.asarray(cov)))
    eig(jnp.asarray(cov[::-1].copy()))  # a second call: no retrace
    w64, v64 = np.linalg.eigh(cov.astype(np.float64))
    scale = np.abs(w64).max(axis=1, keepdims=True)
    np.testing.assert_allclose(w / scale, w64 / scale, atol=2e-6)
    np.testing.assert_allclose(np.einsum("nij,nik->njk", v, v), np.broadcast_to(np.eye(3), v.shape), atol=2e-6)
    # The smallest eigenvector (the normal), up to sign, wherever it is defined (a gap).
    gap = (w64[:, 1] - w64[:, 0]) / scale[:, 0]
    defined = gap > 1e-3
    cos = np.abs(np.sum(v[:, :, 0] * v64[:, :, 0], axis=-1))
    assert defined.sum() > 150 and cos[defined].min() > 1 - 1e-5, cos[defined].min()
    # Degenerate inputs give unit vectors, never NaN: zero matrix, identity, rank one.
    odd = jnp.stack([jnp.zeros((3, 3)), jnp.eye(3), jnp.outer(jnp.arange(1.0, 4.0), jnp.arange(1.0, 4.0))])
    _, vo = jax.jit(jax.vmap(pointcloud._eigh_3x3))(odd)
    np.testing.assert_allclose(np.linalg.norm(np.asarray(vo)[:, :, 0], axis=-1), 1.0, atol=1e-6)


def test_closed_form_normal_derivative_matches_the_eigh_one():
    rng = np.random.default_rng(1)
    cov = jnp.asarray(_covariances(rng, 100)[::5])  # kind 0: well-conditioned spectra
    tangent = jnp.asarray(rng.normal(size=cov.shape), jnp.float32)
    jvp = lambda f: jax.jit(jax.vmap(lambda c, t: jax.jvp(f, (c,), (t,))))  # noqa: E731
    v_ref, d_ref = jvp(pointcloud.smallest_eigenvector)(cov, tangent)
    v_new, d_new = jvp(pointcloud._smallest_eigenvector_3x3)(cov, tangent)
    sign = np.sign(np.sum(np.asarray(v_ref) * np.asarray(v_new), axis=-1, keepdims=True))
    np.testing.assert_allclose(sign * np.asarray(v_new), v_ref, atol=1e-5)
    np.testing.assert_allclose(sign * np.asarray(d_new), d_ref, rtol=1e-3, atol=1e-3)


def test_knn_ranking_ignores_garbage_in_invalid_references():
    rng = np.random.default_rng(2)
    ref = rng.normal(size=(50, 3)).astype(np.float32)
    valid = rng.random(50) > 0.3
    ref_bad = ref.copy()
    ref_bad[~valid] = np.nan  # invalid slots may hold anything
    query = rng.normal(size=(20, 3)).astype(np.float32)
    sq, idx = jax.jit(pointcloud.knn, static_argnums=2)(jnp.asarray(query), jnp.asarray(ref_bad), 4,
                                                       ref_valid=jnp.asarray(valid))
    full = ((query[:, None].astype(np.float64) - ref[None]) ** 2).sum(-1)
    full[:, ~valid] = np.inf
    np.testing.assert_allclose(np.asarray(sq), np.sort(full, axis=1)[:, :4], rtol=1e-5, atol=1e-6)
    assert valid[np.asarray(idx)].all()


# 2×4 and 3×5 tiles of 8×8 pixels; 8×20 tiles of 16×16 (the edge grows with the grid, _tile_edge).
@pytest.mark.parametrize("height,width", [(16, 32), (24, 40), (128, 320)])
@pytest.mark.parametrize("search", ["native", "xla"])  # pcal_jax.native's custom call / XLA ops
def test_grid_knn_equals_numpy_brute_force(height, width, search):
    if search == "native" and not native.available():
        pytest.skip("native kernels not built here")
    with contextlib.nullcontext() if search == "native" else native.disabled():
        _check_grid_knn(height, width)
        # A new function object each time: jit would reuse the traces of pointcloud.knn itself.
        calls = jax.jit(functools.partial(pointcloud.knn), static_argnums=2, static_argnames="ref_grid").lower(
            jnp.zeros((4, 3)), jnp.zeros((height * width, 3)), 3, ref_grid=(height, width)).as_text()
        assert ("pcal_grid_knn" in calls) == (search == "native")


def _check_grid_knn(height, width):
    # A room-like panorama cloud (a sphere of varying radius), some invalid pixels, queries
    # near the surface, far outside (every tile must be opened) and exactly on points.
    rng = np.random.default_rng(4)
    v = (np.arange(height) + 0.5) / height * np.pi - np.pi / 2
    u = (np.arange(width) + 0.5) / width * 2 * np.pi - np.pi
    uu, vv = np.meshgrid(u, v)
    radius = 2.0 + 0.5 * np.sin(3 * uu) * np.cos(vv)
    cloud = np.stack([np.cos(vv) * np.sin(uu), np.cos(vv) * np.cos(uu), -np.sin(vv)], -1) * radius[..., None]
    cloud = cloud.reshape(-1, 3).astype(np.float32)
    valid = rng.random(len(cloud)) > 0.2
    valid[: width * 2] = False  # whole invalid rows: empty tiles
    query = np.concatenate([cloud[rng.choice(len(cloud), 40)] + rng.normal(scale=0.05, size=(40, 3)),
                            rng.normal(scale=10.0, size=(8, 3)), cloud[valid][:4]]).astype(np.float32)
    knn = jax.jit(functools.partial(pointcloud.knn), static_argnums=2, static_argnames=("chunk", "ref_grid"))
    for k in (1, 15):
        sq, idx = knn(jnp.asarray(query), jnp.asarray(cloud), k, ref_valid=jnp.asarray(valid), chunk=16,
                      ref_grid=(height, width))
        full = ((query[:, None].astype(np.float64) - cloud[None]) ** 2).sum(-1)
        full[:, ~valid] = np.inf
        want = np.sort(full, axis=1)[:, :k]
        np.testing.assert_allclose(np.asarray(sq), want, rtol=1e-5, atol=1e-7)
        assert valid[np.asarray(idx)].all()
        np.testing.assert_allclose(np.take_along_axis(full, np.asarray(idx), axis=1), want, rtol=1e-5, atol=1e-7)
    # Fewer valid references than k: the extra slots are empty, as in the brute-force path.
    few = np.zeros(len(cloud), bool)
    few[[5, 77, 300]] = True
    sq, idx = knn(jnp.asarray(query[:6]), jnp.asarray(cloud), 5, ref_valid=jnp.asarray(few), chunk=16,
                  ref_grid=(height, width))
    assert np.isfinite(np.asarray(sq)[:, :3]).all() and np.isinf(np.asarray(sq)[:, 3:]).all()
    assert (np.asarray(idx)[:, 3:] == -1).all() and set(np.asarray(idx)[:, :3].ravel()) == {5, 77, 300}
    with pytest.raises(ValueError, match="ref_grid"):
        pointcloud.knn(jnp.asarray(query), jnp.asarray(cloud), 3, ref_grid=(height, width + 1))
    assert pointcloud._tile_edge(height, width) == (16 if height * width > 512 * 64 else 8)


def test_reduce_window_variant_is_the_model_max_pool():
    # The xla section's maxpool_reduce_window variant must compute what model.max_pool_3x3
    # does, values and gradient, or its timing compares different networks.
    from pcal_jax.model import max_pool_3x3

    x = jnp.round(jax.random.normal(jax.random.PRNGKey(0), (2, 8, 16, 3)), 1)  # with ties
    np.testing.assert_array_equal(jax.jit(bench._max_pool_reduce_window)(x), jax.jit(max_pool_3x3)(x))
    g = jax.random.normal(jax.random.PRNGKey(1), x.shape)
    grads = [jax.jit(jax.grad(lambda x, f=f: jnp.sum(f(x) * g)))(x) for f in (bench._max_pool_reduce_window, max_pool_3x3)]
    np.testing.assert_allclose(grads[0], grads[1], atol=1e-6)


# ------------------------------------------------------------------- PyTorch reference


def test_torch_unet_computes_the_flax_unet():
    torch = pytest.importorskip("torch")
    from pcal_jax.convert import import_pano3d_state_dict

    model = make_model("smoke")
    torch.manual_seed(0)
    net = bench.torch_unet(model.config).eval()
    with torch.no_grad():
        for module in net.modules():
            if isinstance(module, torch.nn.BatchNorm2d):  # non-trivial statistics and affine
                module.running_mean.uniform_(-0.2, 0.2)
                module.running_var.uniform_(0.5, 1.5)
                module.weight.uniform_(0.5, 1.5)
                module.bias.uniform_(-0.1, 0.1)
    variables, config, report = import_pano3d_state_dict(net.state_dict())
    assert config == model.config and report["filters_checked"] == len(model.config.features)
    images = np.random.default_rng(3).uniform(size=(2, 16, 32, 3)).astype(np.float32)
    want = np.asarray(jax.jit(lambda v, x: model.apply(v, x, train=False))(variables, jnp.asarray(images)))
    with torch.no_grad():
        got = net(torch.from_numpy(images).permute(0, 3, 1, 2).contiguous()).numpy()
    np.testing.assert_allclose(got, want, rtol=1e-4, atol=1e-5)


def test_maxpool_section_compares_the_same_network_both_ways():
    result = bench.task_maxpool({"preset": "smoke", "batches": [2], "repeats": 1})
    (row,) = result["rows"]
    assert row["grad_rel_diff"] < 1e-5, row  # the same gradient: a timing of the same network
    assert row["reduce_window_s"] > 0 and row["slices_s"] > 0
    from pcal_jax import model as model_lib

    assert model_lib.max_pool_3x3 is not bench._max_pool_reduce_window  # restored after the task
    text = bench.render_maxpool([result], bench._bench_presets()["smoke"])
    assert "| 2 |" in text and "speed-up" in text


def test_ynn_section_compiles_one_lowering_both_ways():
    result = bench.task_ynn({"preset": "smoke", "batches": [2], "repeats": 1})
    assert [(r["kind"], r["batch"]) for r in result["rows"]] == [("fwd", 2), ("fwdbwd", 2)]
    for row in result["rows"]:
        assert row["rel_diff"] < 1e-5, row  # the same network, only the kernels differ
        assert row["ynn_fusions"]["project"] == 0, row
        assert row["xla_default_s"] > 0 and row["project_s"] > 0
    text = bench.render_ynn([result], bench._bench_presets()["smoke"])
    assert "| fwdbwd | 2 |" in text and "xla_cpu_experimental_ynn_fusion_type" in text


def test_remat_section_measures_the_same_gradient_under_each_policy():
    result = bench.task_remat({"preset": "smoke", "repeats": 1})
    assert set(result["time_s"]) == {"none", "dots_saveable", "nothing_saveable"}
    assert result["rel_diff"] < 1e-5, result  # rematerialising recomputes, it does not change the gradient
    assert all(v is None or v >= 0 for v in result["temp_mb"].values())
    text = bench.render_remat([result], bench._bench_presets()["smoke"])
    assert "| dots_saveable |" in text
