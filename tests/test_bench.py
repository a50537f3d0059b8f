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
* the full-resolution Chamfer / normal reference equals a NumPy float64 evaluation of its
  formulas, and the bench's reduce-window max-pool equals the model's (the PyTorch reference
  UNet, ``experiments.bench.torch_unet``, is checked against the Flax one in test_convert.py);
* BENCHMARKS.md updates replace only their own blocks; every section has one study.
"""

from __future__ import annotations

import contextlib
import functools
import gzip
import json
from collections import Counter

import chex
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from experiments.bench import cli, inputs, knn, lib, network, presets, profile, render, runner, step, timing
from experiments.configs import ALL_METHODS
from pcal_jax import model as model_lib
from pcal_jax import knn as knn_lib
from pcal_jax import native, pointcloud, sphere, warp
from pcal_jax.data import DATA_PRESETS
from pcal_jax.model import init_variables, make_model, max_pool_3x3

# ------------------------------------------------------------------- BENCHMARKS.md blocks


def test_update_keeps_everything_but_its_own_blocks():
    text = "# Benchmarks\n\nHand-written intro.\n"
    once = render.update_benchmarks_text(text, {"default:step": "table A\n"}, order=render.block_order())
    assert once.startswith(text.rstrip("\n"))  # the hand-written part survives byte for byte
    assert render.BEGIN in once and render.END in once and "table A" in once
    twice = render.update_benchmarks_text(once + "\n## Notes after the region\n", {"paper:step": "table P\n"},
                                         order=render.block_order())
    assert "table A" in twice and "table P" in twice and twice.endswith("## Notes after the region\n")
    assert twice.index("default:step") < twice.index("paper:step")  # canonical order
    replaced = render.update_benchmarks_text(twice, {"default:step": "table B\n"}, order=render.block_order())
    assert "table A" not in replaced and "table B" in replaced and "table P" in replaced
    assert replaced.count(render.BEGIN) == 1 and replaced.count("<!-- bench:block default:step -->") == 1
    # Idempotent: the same update twice gives the same file.
    assert render.update_benchmarks_text(replaced, {"default:step": "table B\n"}, order=render.block_order()) == replaced
    with pytest.raises(ValueError, match="whitespace"):
        render.update_benchmarks_text(text, {"bad key": "x"})


def test_render_step_computes_per_sample_and_overhead():
    result = {"method": "ours", "step_median_s": {"none": 2.0}, "samples": 8, "compile_s": 30.0,
              "peak_rss_mb": 1500.0, "xla_memory": {"temp_mb": 100.0}, "required_work": {"none": ["fwdbwd@2", "fwdbwd@6"]},
              "required_s": {"none": 1.6}, "logs": {"none": {"stretch_views": 0.0}}, "network_s": {"fwdbwd@2": 0.4},
              "load_before": 1.0, "load_after": 2.0}
    text = step.render_step([result], presets.bench_presets()["smoke"])
    row = next(line for line in text.splitlines() if line.startswith("| ours"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[0] == "ours (stretch not taken)"
    assert cells[1] == "2.00 s" and cells[2] == "250 ms"  # 2 s / 8 samples
    assert cells[-1] == "1.25"  # 2.0 / 1.6
    assert cells[4] == "—" and cells[5] == "1.46 GB"  # no stepping peak measured; peak with compile


def test_step_block_names_each_network_once():
    plain = "source checkpoint source_default.msgpack (sha256 8038f10ec5ee)"
    note = step._networks_note([{"networks": {"none": plain, "stretch": plain + ", depths × 0.5 for the stretch branch"}},
                                {"networks": {"none": "random init (no checkpoint)"}}])
    assert note.count(plain) == 1 and "depths × 0.5" in note and "random init" in note


def test_default_preset_times_ours_in_mixed_precision_beside_float32():
    plan = step.plan_step(presets.bench_presets()["default"], ["ours"], {"preset": "default"})
    dtypes = [lib.knobs(presets.task_config(presets.bench_presets()["default"], task)).network_dtype for task, _ in plan]
    assert dtypes == ["float32", "bfloat16"]
    result = {"method": "ours", "network_dtype": "bfloat16", "step_median_s": {"none": 2.0}, "samples": 8,
              "compile_s": 30.0, "peak_rss_mb": 900.0, "xla_memory": {}, "required_work": {"none": ["fwdbwd@1"]},
              "required_s": {"none": 1.6},
              "logs": {"none": {"stretch_views": 0.0}}, "network_s": {"fwdbwd@1": 0.8}}
    text = step.render_step([result], presets.bench_presets()["default"])
    assert "| ours (stretch not taken, bfloat16) |" in text


def test_running_peak_rss_forgets_what_came_before_the_reset():
    # The stepping peak must exclude the compiler's transient memory: after a reset the
    # kernel's high-water mark drops below a freed 300 MB buffer, and a new 100 MB buffer
    # shows in it again. (Skipped where /proc cannot reset the counter.)
    big = np.ones(300 * 2**20, np.uint8)
    before = timing.running_peak_rss_mb()
    del big
    if not timing.reset_peak_rss():
        pytest.skip("this kernel cannot reset the peak RSS (/proc/self/clear_refs)")
    after_reset = timing.running_peak_rss_mb()
    assert after_reset < before - 250
    small = np.ones(100 * 2**20, np.uint8)
    assert timing.running_peak_rss_mb() > after_reset + 90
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
    if not timing.release_freed_heap():
        pytest.skip("not glibc: no malloc_trim")
    assert rss_mb() < freed - 100
    assert sum(float(b[0]) for b in kept) == len(kept)  # the live blocks are untouched


def test_step_network_scales_the_checkpoint_for_the_stretch_branch():
    # Steps are timed on the shipped source checkpoint; its stretch-branch variant must give
    # exactly half of every depth (the ReLU head is positively homogeneous) and so a small scene,
    # while the plain checkpoint's prediction is a medium one (no stretch).
    model = make_model("default")
    none, text_none = inputs.step_network(model, "default", "none")
    half, text_half = inputs.step_network(model, "default", "stretch")
    assert "checkpoint" in text_none and "stretch" in text_half
    images, _ = inputs.rendered_batch(1, *model.config.resolution, style="target", seed=inputs.STEP_ROOM_SEED)
    predict = jax.jit(lambda v, x: model.apply(v, x, train=False))
    d_none, d_half = (np.asarray(predict(v, jnp.asarray(images))) for v in (none, half))
    np.testing.assert_allclose(d_half, inputs.STRETCH_DEPTH_SCALE * d_none, rtol=1e-5, atol=1e-6)
    cfg = lib.preset_config("default")
    assert [bool(f) for f in lib.scene_size(jnp.asarray(d_none[0]), cfg)] == [False, False]
    assert [bool(f) for f in lib.scene_size(jnp.asarray(d_half[0]), cfg)] == [True, False]
    # No shipped checkpoint (the smoke model): random init with the branch's bias.
    _, text = inputs.step_network(make_model("smoke"), "smoke", "none")
    assert "random init" in text


def test_cli_rejects_bad_arguments():
    with pytest.raises(SystemExit, match="unknown preset"):
        cli.main(["--preset", "huge", "--no-write"])
    with pytest.raises(SystemExit, match="unknown sections"):
        cli.main(["--preset", "smoke", "--sections", "speed", "--no-write"])
    with pytest.raises(SystemExit, match="unknown methods"):
        cli.main(["--preset", "smoke", "--sections", "step", "--methods", "magic", "--no-write"])


def test_every_section_has_one_study_and_its_tasks_exist():
    assert sorted(cli.STUDIES) == sorted(presets.SECTIONS)
    smoke = presets.bench_presets()["smoke"]
    for name, study in cli.STUDIES.items():
        plan = study.plan(smoke, smoke.methods, {"preset": "smoke"})
        kinds = cli.WORKERS if study.interleaved else cli.TASKS
        assert plan and all(task["kind"] in kinds for task, _ in plan), name


# ------------------------------------------------------------------- interleaved workers


def test_interleaved_workers_time_every_timer_once_per_round():
    pytest.importorskip("torch")
    # A real worker (the smoke UNet in PyTorch at batch 1; two timers), three rounds.
    results = runner.run_interleaved([({"preset": "smoke", "kind": "torch", "batch": 1}, {})], 3, timeout=120,
                                     echo=False)
    assert [r.get("error") for r in results] == [None]
    (r,) = results
    assert r["batch"] == 1 and r["task"]["batch"] == 1
    assert sorted(r["times"]) == ["torch:channels_last", "torch:nchw"]
    assert all(len(ts) == 3 and all(t > 0 for t in ts) for ts in r["times"].values())
    assert r["peak_rss_mb"] > 0 and r["load_before"] <= r["load_after"]


def test_interleaved_worker_that_fails_is_an_error_naming_it():
    plan = [({"preset": "smoke", "kind": "no_such_worker"}, {})]
    (result,) = runner.run_interleaved(plan, 1, timeout=120, echo=False)
    assert "worker exited with 1" in result["error"] and "no_such_worker" in result["error"]
    assert result["task"]["kind"] == "no_such_worker"


def test_vs_torch_ratios_are_taken_within_each_round():
    step_result = {"task": {"kind": "step", "branches": ["none", "stretch"]}, "method": "ours", "B": 4, "N": 1,
                   "resolution": [16, 32], "networks": {"none": "random init"},
                   "logs": {"none": {"stretch_views": 0.0}, "stretch": {"stretch_views": 8.0}},
                   "required_work": {"none": ["fwdbwd@4", "fwdbwd@4"], "stretch": ["fwdbwd@4", "fwdbwd@4", "ref@8"]},
                   "fwdbwd_flops": 2e11, "times": {"step:none": [10.0, 24.0, 11.0], "step:stretch": [13.0, 26.0, 14.0],
                             "xla:fwdbwd": [4.0, 10.0, 5.0]}}
    torch_result = {"task": {"kind": "torch"}, "torch_version": "x", "threads": 2, "batch": 4,
                    "times": {"torch:nchw": [5.0, 10.0, 5.5], "torch:channels_last": [6.0, 12.0, 6.0]}}
    text = step.render_vs_torch([step_result, torch_result], presets.bench_presets()["smoke"])
    assert "faster layout, nchw" in text
    # Not taken: 10/10, 24/20, 11/11 -> median 1.00, range 1.00-1.20; over XLA: 1.25, 1.20, 1.10.
    assert "| ours step (stretch not taken) | 2×fwd+bwd(4) | 11.0 s | — | 1.00 (1.00–1.20) | 1.20 (1.10–1.25) |" in text
    assert "| ours step (stretch taken) |" in text and "1.30 (1.27–1.30)" in text
    # XLA's network over oneDNN's: 4/5, 10/10, 5/5.5 -> 0.4, 0.5, 0.4545 (with the factor 2).
    # 200 GFLOP over the medians: XLA 5 s -> 40 GFLOP/s; oneDNN nchw 5.5 s -> 36.
    assert "| XLA fwd+bwd(4), the step's options | — | 5.00 s | 40 | 0.45 (0.40–0.50) | 0.50 |" in text
    assert "| oneDNN fwd+bwd(4), nchw | — | 5.50 s | 36 | 0.50 (0.50–0.50) |" in text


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
    preset = presets.bench_presets()["smoke"]
    model = make_model(preset.model)
    variables = init_variables(model, jax.random.PRNGKey(0))
    return preset, model, variables


@pytest.mark.parametrize("name,per_loss", [(m, False) for m in ALL_METHODS] + [("ours", True), ("tent", True)])
def test_required_work_is_what_the_step_computes(smoke_setup, name, per_loss):
    preset, model, variables = smoke_setup
    config = lib.with_knobs(preset.adapt, views_per_loss=per_loss)
    knobs = lib.knobs(config)
    method = lib.get_method(name)
    # A view per loss doubles the views ours/tent make (the official step's work).
    b, n = knobs.batch_size, knobs.num_views * (2 if per_loss else 1)
    h, w = model.config.resolution
    batch = {"images": jnp.zeros((b, h, w, 3)), "weights": jnp.ones((b,))}
    for key in method.requires:
        batch[key] = jnp.zeros((b, h, w, 3)) if key.endswith("images") else jnp.ones((b, h, w))
    adapter = lib.make_adapter(method, model, config, compiler_options={})  # {}: nestable in make_jaxpr
    jaxpr = jax.make_jaxpr(adapter.step)(adapter.init(variables), batch, jax.random.PRNGKey(0)).jaxpr
    found = _first_layer_convs(jaxpr, {"fwd": [], "dw": []})
    work = presets.required_work(name, b, n, pseudo_label_rotations=knobs.pseudo_label_rotations)
    assert Counter(found["fwd"]) == Counter(nb for _, nb in work), (name, found, work)
    # Tent's traced step still holds its kernel gradients; XLA drops them, as nothing reads them
    # (tests/test_adapt.py::test_a_bn_affine_step_computes_no_kernel_gradient checks the compiled program).
    assert Counter(found["dw"]) == Counter(nb for kind, nb in work if kind in ("fwdbwd", "fwdbwd_bn")), (name, found, work)
    # Without the stretch branch (a batch of mid-sized scenes), what always runs.
    always = _first_layer_convs(jaxpr, {"fwd": [], "dw": []}, into_conds=False)
    work = presets.required_work(name, b, n, pseudo_label_rotations=knobs.pseudo_label_rotations, stretch_taken=False)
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
    got = profile.trace_exclusive_us(str(tmp_path), reps=2)
    assert dict(got) == {"outer": 25.0, "a": 15.0, "b": 7.5, "c": 2.5, "d": 15.0}


def test_hlo_sources_attribute_instructions_to_their_functions():
    def f(x, y):
        _, idx = lib.knn(x, y, 3, chunk=16)
        return jnp.sum(idx) + jnp.sum(jnp.sin(x))

    x = jnp.ones((32, 3))
    text = jax.jit(f).lower(x, x).compile().as_text()
    sources = profile.hlo_sources(text)
    # chunk 16 < 32 queries: a lax.map, i.e. a while loop — a container, not counted itself.
    containers = profile.hlo_containers(text)
    assert containers and all(n.startswith("while") for n in containers), containers
    cats = {name: profile.categorize(stack) for name, stack in sources.items()}
    topk = [n for n in sources if any(fn.startswith("_select_neighbours") for _, fn in sources[n])]
    assert topk, "no instruction was traced back to knn._select_neighbours"
    assert all(cats[n] == "kNN search" for n in topk)
    # The native grid search (a custom call) is attributed to the kNN as well.
    grid = jax.jit(lambda q, r: lib.knn(q, r, 3, ref_grid=(8, 16), backend="grid")).lower(x, jnp.ones((128, 3)))
    grid_sources = profile.hlo_sources(grid.compile().as_text())
    calls = [n for n, stack in grid_sources.items() if any("pcal_jax/native/" in f for f, _ in stack)]
    assert bool(calls) == native.enabled()
    assert all(profile.categorize(grid_sources[n]) == "kNN search" for n in calls)
    assert profile.categorize([("/x/pcal_jax/model.py", "UNet.__call__")]) == "network (fwd + bwd)"
    assert profile.categorize([("/x/optax/_src/transform.py", "update")]) == "optimizer update"
    assert profile.categorize([("op_name:", "")]) == "unattributed (no source info)"


def test_a_fusion_goes_to_the_part_most_of_its_instructions_come_from():
    net, step = [("/x/pcal_jax/model.py", "ReluBN.__call__")], [("/x/pcal_jax/adapt.py", "forward")]
    sources = {"fusion.1": step, "reduce.1": net, "mul.1": net, "add_any.1": step, "param.1": [("op_name:", "")],
               "fusion.2": step, "select.2": step, "read.2": net, "copy.3": net}
    fused = {"fusion.1": ["reduce.1", "mul.1", "add_any.1", "param.1"], "fusion.2": ["select.2", "read.2"]}
    assert profile.thunk_category("fusion.1", sources, fused) == "network (fwd + bwd)"
    assert profile.thunk_category("fusion.2", sources, fused) == "step bookkeeping (finite checks, select)"  # tie: root's
    assert profile.thunk_category("copy.3", sources, fused) == "network (fwd + bwd)"  # not a fusion: its own frame
    # On a real program: every fusion maps to instructions of its own fused computation.
    text = jax.jit(lambda x: jnp.sum(jnp.sin(x) * 2.0, axis=0)).lower(jnp.ones((64, 8))).compile().as_text()
    found = profile.hlo_fused_instructions(text)
    fusions = [line.split("=")[0].split("%")[1].strip() for line in text.splitlines() if " fusion(" in line]
    assert fusions and all(found[f] for f in fusions)
    assert all(i in profile.hlo_sources(text) for f in fusions for i in found[f])


# ------------------------------------------------------------------- the full-resolution reference


def _numpy_weighted_full(depth, view_depth, view_valid, rotation, translation, k, max_sq_dist):
    """The subsample section's reference in float64 NumPy, by brute force: every valid pixel of D̂
    a query weighted by cos(latitude), PCA normals of its k nearest D̂ points moved by R⁻¹, the
    k nearest valid view points, pairs at or beyond ``max_sq_dist`` dropped. Also: the share cut."""
    h, w = depth.shape
    weight = np.cos(np.asarray(sphere.pixel_lonlat(h, w)[1], np.float64)).reshape(-1)
    p = np.asarray(sphere.depth_to_points(depth), np.float64).reshape(-1, 3)
    ok = np.asarray(depth).reshape(-1) > 0
    y = np.asarray(sphere.depth_to_points(view_depth), np.float64).reshape(-1, 3)
    y = y[(np.asarray(view_valid) & (np.asarray(view_depth) > 0)).reshape(-1)]
    r, t = np.asarray(rotation, np.float64), np.asarray(translation, np.float64)
    x = (p - t) @ r  # Rᵀ (p − t), row-wise
    sums, cut = np.zeros(4), 0
    for sl in (slice(i, i + 512) for i in range(0, len(p), 512)):
        near = p[ok][np.argsort(((p[sl, None] - p[ok][None]) ** 2).sum(-1), axis=1)[:, :k]]
        centred = near - near.mean(1, keepdims=True)
        normals = np.linalg.eigh(np.einsum("nki,nkj->nij", centred, centred))[1][:, :, 0] @ np.linalg.inv(r).T
        normals /= np.linalg.norm(normals, axis=1, keepdims=True)
        dist = ((x[sl, None] - y[None]) ** 2).sum(-1)
        order = np.argsort(dist, axis=1)[:, :k]
        nearest = dist[np.arange(len(order)), order[:, 0]]
        used = ok[sl] & (nearest < max_sq_dist)
        cut += int((ok[sl] & ~used).sum())
        wi = weight[sl] * used
        plane = np.abs(np.einsum("ni,nki->nk", normals, y[order] - x[sl, None]))
        sums += [(wi * nearest).sum(), wi.sum(), (wi[:, None] * plane).sum(), wi.sum() * k]
    return sums[0] / sums[1], sums[2] / sums[3], cut / ok.sum()


@pytest.mark.parametrize("height,width", [(24, 48), (32, 128)])  # brute-force / grid search of the view
def test_weighted_full_reference_is_its_numpy_definition(height, width):
    images, depths = inputs.rendered_batch(1, height, width, seed=300)
    image, depth = jnp.asarray(images[0]), jnp.asarray(depths[0]).at[:3].set(0.0)  # invalid rows
    rotation, translation = warp.sample_relative_pose(jax.random.PRNGKey(1), max_translation=0.5)
    _, view_depth, view_valid = warp.synthesize_view(image, depth, rotation, translation)
    view_depth = view_depth * 1.05  # a prediction error: queries sit off the view's surface
    got = jax.jit(lambda d, v: knn.weighted_full_chamfer_normal(
        d, v, view_valid, rotation, translation, num_neighbors=15, max_sq_dist=0.05))(depth, view_depth)
    chamfer, normal, cut = _numpy_weighted_full(depth, view_depth, view_valid, rotation, translation, 15, 0.05)
    assert 0 < cut < 0.5, cut  # the outlier cut is exercised
    np.testing.assert_allclose(float(got[0]), chamfer, rtol=1e-5)
    # Normals where the PCA is ill-conditioned (edges, corners) differ between float32 and float64.
    np.testing.assert_allclose(float(got[1]), normal, rtol=2e-3)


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
    sq, idx = jax.jit(knn_lib.knn, static_argnums=2)(jnp.asarray(query), jnp.asarray(ref_bad), 4,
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
        # A new function object each time: jit would reuse the traces of knn.knn itself.
        calls = jax.jit(functools.partial(knn_lib.knn, backend="grid"), static_argnums=2,
                        static_argnames="ref_grid").lower(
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
    knn = jax.jit(functools.partial(knn_lib.knn, backend="grid"), static_argnums=2,
                  static_argnames=("chunk", "ref_grid"))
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
        knn_lib.knn(jnp.asarray(query), jnp.asarray(cloud), 3, ref_grid=(height, width + 1))
    assert knn_lib._tile_edge(height, width) == (16 if height * width > 512 * 64 else 8)


def test_reduce_window_variant_is_the_model_max_pool():
    # The xla section's maxpool_reduce_window variant must compute what model.max_pool_3x3
    # does, values and gradient, or its timing compares different networks.
    x = jnp.round(jax.random.normal(jax.random.PRNGKey(0), (2, 8, 16, 3)), 1)  # with ties
    np.testing.assert_array_equal(jax.jit(network.max_pool_reduce_window)(x), jax.jit(max_pool_3x3)(x))
    g = jax.random.normal(jax.random.PRNGKey(1), x.shape)
    grads = [jax.jit(jax.grad(lambda x, f=f: jnp.sum(f(x) * g)))(x) for f in (network.max_pool_reduce_window, max_pool_3x3)]
    np.testing.assert_allclose(grads[0], grads[1], atol=1e-6)


# ------------------------------------------------------------------- network studies


def test_maxpool_section_compares_the_same_network_both_ways():
    result = network.task_maxpool({"preset": "smoke", "batches": [2], "repeats": 1})
    (row,) = result["rows"]
    assert row["grad_rel_diff"] < 1e-5, row  # the same gradient: a timing of the same network
    assert row["reduce_window_s"] > 0 and row["slices_s"] > 0
    assert model_lib.max_pool_3x3 is not network.max_pool_reduce_window  # restored after the task
    text = network.render_maxpool([result], presets.bench_presets()["smoke"])
    assert "| 2 |" in text and "speed-up" in text


def test_ynn_section_compiles_one_lowering_both_ways():
    result = network.task_ynn({"preset": "smoke", "batches": [2], "repeats": 1})
    assert [(r["kind"], r["batch"]) for r in result["rows"]] == [("fwd", 2), ("fwdbwd", 2)]
    for row in result["rows"]:
        assert row["rel_diff"] < 1e-5, row  # the same network, only the kernels differ
        assert row["ynn_fusions"]["project"] == 0, row
        assert row["xla_default_s"] > 0 and row["project_s"] > 0
    text = network.render_ynn([result], presets.bench_presets()["smoke"])
    assert "| fwdbwd | 2 |" in text and "xla_cpu_experimental_ynn_fusion_type" in text


def test_remat_section_measures_the_same_gradient_under_each_policy():
    # Two of the three policies, at the tests' LLVM level (the gradient is the same at any level).
    result = network.task_remat({"preset": "smoke", "repeats": 1, "policies": ["none", "nothing_saveable"],
                                 "compiler_options": {"xla_cpu_experimental_ynn_fusion_type": ""}})
    assert set(result["time_s"]) == {"none", "nothing_saveable"}
    assert result["rel_diff"] < 1e-5, result  # rematerialising recomputes, it does not change the gradient
    assert all(v is None or v >= 0 for v in result["temp_mb"].values())
    text = network.render_remat([result], presets.bench_presets()["smoke"])
    assert "| nothing_saveable |" in text


def test_adapt_study_runs_the_online_protocol():
    """The adapt study (ours, online protocol, M points) on one smoke scene: one step per batch."""
    # M = the smoke preset's own num_points (one of its study's): the step is then the program the
    # sweep and test_adapt compile, found in the persistent cache instead of compiled again.
    m = lib.knobs(presets.bench_presets()["smoke"].adapt).num_points
    assert m in presets.bench_presets()["smoke"].subsample_points
    row = step.task_adapt({"preset": "smoke", "M": m, "scenes": 1})
    batch = lib.knobs(presets.bench_presets()["smoke"].adapt).batch_size
    assert row["steps"] == -(-row["images"] // batch) and row["skipped"] == 0
    assert np.isfinite(row["mae"]) and np.isfinite(row["mae_before"]) and row["mae"] != row["mae_before"]


def test_sharded_step_equals_single_device_step():
    # The devices section's task in this process (conftest gives every test process two CPU
    # devices): ours' smoke step, batch axis over 2 devices. At the smoke data's image size, its
    # single-device program is the one the adapt study above (and test_adapt, the smoke sweep)
    # compile: found in the persistent cache, not compiled again.
    assert len(jax.devices()) >= 2, "conftest sets --xla_force_host_platform_device_count=2"
    data = DATA_PRESETS["smoke"]
    result = step.task_devices({"preset": "smoke", "kind": "devices", "devices": 2, "repeats": 1,
                                "size": (data.height, data.width)})
    assert result["devices"] == 2 and result["platform"] == "cpu"
    # Same loss, gradient and update up to float reassociation of the all-reduce.
    assert result["loss_rel_diff"] < 1e-5, result
    # Gradient and update: ours' discrete choices (kNN, splat) amplify last-bit differences
    # of the per-device convolutions, so allow 0.1 % of the largest gradient entry; a wrong
    # reduction across devices (a sum instead of a mean, a missing all-reduce) is off by ~100 %.
    # (No bound on the parameters themselves: Adam's first step moves each by at most ≈ lr,
    # so any bound below 2 lr would be a matter of luck on noise-level gradient entries.)
    assert result["grad_rel_diff"] < 1e-3, result


def test_compile_section_compiles_one_lowering_under_each_variant():
    # no_adaptation: a step without floating-point work, so every variant gives the same output.
    result = step.task_compile({"preset": "smoke", "method": "no_adaptation", "repeats": 1})
    names = [name for name, _ in step.COMPILE_VARIANTS]
    assert list(result["compile_s"]) == names and list(result["step_s"]) == names
    assert result["options"]["project"] == lib.step_compiler_options()
    for name, changes in step.COMPILE_VARIANTS:
        assert result["options"][name] == {**lib.step_compiler_options(), **changes}
    assert result["rel_diff"] == 0.0
    text = step.render_compile([result], presets.bench_presets()["smoke"])
    assert "| no_adaptation |" in text and "compile, O3" in text and "`xla_backend_optimization_level=3`" in text
