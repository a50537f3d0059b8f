"""Map-free localization (pcal_jax.tasks.localization, experiments.localization) against independent truth.

- the COLMAP <-> ours conversion on a hand-made pose, checked by COLMAP's own projection;
- a query rendered at a known pose, localized against a reference with ground-truth depth:
  centimetre error; a query of another room and a blank query: a failure with a reason;
- the batched view synthesis compiles once and equals the per-view ``warp``;
- the experiment's rooms honour their target domain's rig (heights, capture mask on the image
  only, layouts of the domain's mix);
- the network-feature retrieval ranks first the map view at the query's own pose;
- bootstrap intervals contain their point estimate and shrink with more queries;
- the smoke preset end to end, resumed.
"""

import json
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from pcal_jax import sphere, warp
from pcal_jax.data.domains import TARGET_DOMAINS
from pcal_jax.data.render import render_panorama, sample_camera_positions
from pcal_jax.data.scenes import make_scene
from pcal_jax.model import make_model
from pcal_jax.tasks.localization import (LocalizationConfig, build_map, estimate_pose, frames, localize, pose_errors,
                                         retrieval, retrieve, synthesis)

pycolmap = pytest.importorskip("pycolmap", reason='needs the localization extra: pip install -e ".[localization]"')
pytest.importorskip("cv2", reason='needs the localization extra: pip install -e ".[localization]"')


def test_pose_conversion_on_a_hand_made_pose():
    # Our camera at (1, 2, 0.5) turned 90° right: it looks along world +x, its right is world −y.
    rotation = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(rotation, np.asarray(sphere.rotation_matrix(np.pi / 2)), atol=1e-6)
    centre = np.array([1.0, 2.0, 0.5])
    rc, tc = frames.pose_to_colmap(rotation, centre)
    world = np.array([[3.0, 2.0, 0.5],   # 2 m straight ahead
                      [1.0, 2.0, 1.5],   # 1 m above
                      [1.0, 1.0, 0.5]])  # 1 m to the right
    in_colmap = frames.points_to_colmap(world) @ rc.T + tc
    # COLMAP's camera: x right, y down, z forward.
    np.testing.assert_allclose(in_colmap, [[0, 0, 2], [0, -1, 0], [1, 0, 0]], atol=1e-12)
    back_r, back_t = frames.pose_from_colmap(rc, tc)
    np.testing.assert_allclose(back_r, rotation, atol=1e-12)
    np.testing.assert_allclose(back_t, centre, atol=1e-12)
    # COLMAP's equirectangular projection of those points is our pixel + 0.5.
    height, width = 32, 64
    camera = pycolmap.Camera(model="EQUIRECTANGULAR", width=width, height=height, params=[width, height])
    ours, _ = sphere.points_to_pixels(jnp.asarray((world - centre) @ rotation, jnp.float32), height, width)
    for point, xy in zip(in_colmap, np.asarray(ours)):
        np.testing.assert_allclose(camera.img_from_cam(point), frames.pixels_to_colmap(xy), atol=1e-3)


def test_estimate_pose_recovers_a_pose_through_outliers_and_fails_clearly():
    rng = np.random.default_rng(0)
    points = rng.uniform(-4, 4, (200, 3))
    rotation = np.asarray(sphere.rotation_matrix(2.5, 0.1, -0.05), np.float64)  # behind-the-camera points too
    centre = np.array([0.7, -0.4, 0.2])
    xy = np.asarray(sphere.points_to_pixels(jnp.asarray((points - centre) @ rotation, jnp.float32), 128, 256)[0],
                    np.float64)
    xy[:50] = rng.uniform(0, 256, (50, 2))  # a quarter gross outliers
    result = estimate_pose(xy, points, 128, 256)
    assert result.success and result.num_inliers >= 140
    t_err, r_err = pose_errors(result.rotation, result.translation, rotation, centre)
    assert t_err < 1e-3 and r_err < 0.05
    few = estimate_pose(xy[:10], points[:10], 128, 256)
    assert not few.success and few.rotation is None and "too few matches" in few.reason
    random = estimate_pose(rng.uniform(0, 256, (100, 2)), points[:100], 128, 256)
    assert not random.success and random.translation is None and random.reason


@pytest.fixture(scope="module")
def room():
    scene = make_scene(3, size="medium", style="target")
    positions = sample_camera_positions(scene, 200, seed=1)
    reference = positions[0]
    image, depth = render_panorama(scene, reference, height=128, width=256)
    config = LocalizationConfig(grid_extent=1.0, grid_size=5, num_yaws=4, map_height=32, map_width=64)
    return scene, positions, reference, build_map(image, depth, config), config


def test_ground_truth_depth_localizes_to_centimetres(room):
    scene, positions, reference, world, config = room
    distance = np.linalg.norm(positions - reference, axis=1)
    picks = np.flatnonzero((distance > 0.3) & (distance <= 1.0))[:3]
    assert len(picks) == 3
    for n, index in enumerate(picks):
        yaw = (-2.0, 0.9, 2.8)[n]
        rotation = np.asarray(sphere.rotation_matrix(yaw), np.float64)
        query, _ = render_panorama(scene, positions[index], height=128, width=256, rotation=rotation)
        found = localize(query, world, config)
        assert found.pose.success, found.pose.reason
        t_err, r_err = pose_errors(found.pose.rotation, found.pose.translation, rotation, positions[index] - reference)
        assert t_err < 0.06 and r_err < 1.5, (t_err, r_err)


def test_no_overlap_and_blank_queries_fail_with_a_reason(room):
    _, _, _, world, config = room
    other = make_scene(11, size="medium", style="target")
    query, _ = render_panorama(other, sample_camera_positions(other, 1, seed=0)[0], height=128, width=256)
    found = localize(query, world, config)
    assert not found.pose.success and found.pose.rotation is None and found.pose.translation is None
    assert "too few" in found.pose.reason
    blank = localize(np.full((128, 256, 3), 0.5, np.float32), world, config)
    assert not blank.pose.success and blank.pose.reason == "no keypoints in the query"
    with pytest.raises(ValueError, match="query must be"):
        localize(query[:64], world, config)


def test_view_synthesis_compiles_once_and_equals_the_per_view_warp():
    key = jax.random.PRNGKey(0)
    image = jax.random.uniform(key, (16, 32, 3))
    depth = 1.0 + 3.0 * jax.random.uniform(jax.random.fold_in(key, 1), (16, 32))
    rotations, translations = synthesis.grid_poses(0.5, 2, 2)
    assert rotations.shape == (8, 3, 3) and translations.shape == (8, 3)
    np.testing.assert_allclose(rotations[1], np.asarray(sphere.rotation_matrix(np.pi)), atol=1e-6)
    np.testing.assert_allclose(translations[:2, :2], [[-0.5, -0.5], [-0.5, -0.5]])
    before = synthesis.synthesize_views._cache_size()
    out = synthesis.synthesize_views(image, depth, jnp.asarray(rotations), jnp.asarray(translations), batch_size=3)
    again = synthesis.synthesize_views(image * 0.5, depth + 1, jnp.asarray(rotations[::-1]),
                                       jnp.asarray(translations + 0.1), batch_size=3)
    assert synthesis.synthesize_views._cache_size() == before + 1  # new values, same shapes: no retrace

    @jax.jit
    def direct(image, depth, rotation, translation):  # one view at a time, straight from warp
        view, view_depth, valid = warp.synthesize_view(image, depth, rotation, translation)
        return warp.fill_holes(view, valid), view_depth, valid

    for k in (0, 5):
        for batch, args in ((out, (image, depth, rotations[k], translations[k])),
                            (again, (image * 0.5, depth + 1, rotations[::-1][k], translations[k] + 0.1))):
            view, view_depth, valid = direct(*args)
            np.testing.assert_allclose(batch[0][k], view, atol=1e-5)
            np.testing.assert_allclose(batch[1][k], view_depth, atol=1e-4)
            np.testing.assert_array_equal(batch[2][k], valid)
            assert 0 < int(valid.sum()) < valid.size  # a real warp: some pixels seen, some holes


def test_retrieval_finds_the_view_and_its_yaw_shift():
    key = jax.random.PRNGKey(2)
    views = jax.random.uniform(key, (5, 16, 32, 3))
    descriptors = retrieval.thumbnail_descriptor(views, 8, 16)
    query = retrieval.thumbnail_descriptor(jnp.roll(views[3], 6, axis=1), 8, 16)  # 6 px = 3 thumbnail columns
    scores, shifts = retrieval.yaw_correlation(query, descriptors)
    assert int(jnp.argmax(scores)) == 3 and int(shifts[3]) == 3
    np.testing.assert_allclose(scores[3], 1.0, atol=1e-5)
    # Two translations × two yaws: the best translation, its rotation with the smallest shift.
    best = retrieval.top_translations(np.array([0.1, 0.2, 0.9, 0.8]), np.array([0, 1, 5, 0]), 2, 1)
    np.testing.assert_array_equal(best, [3])


def test_a_presets_rooms_follow_the_domains_mix_as_quotas():
    from experiments.localization import PRESETS, room_layouts

    preset = PRESETS["default"]  # 3 rooms a domain
    stanford = room_layouts(preset, "stanford")
    assert list(stanford) == list(preset.scene_seeds)
    # 62 % offices, 22 % hallways, ...: of 3 rooms two offices and a hallway, whatever the seeds.
    assert sorted(stanford.values()) == [("office", "medium"), ("office", "medium"), ("office_hallway", "large")]
    assert room_layouts(preset.replace(scene_seeds=(1000, 1001, 1002)), "stanford") == dict(
        zip((1000, 1001, 1002), stanford.values()))
    assert tuple(room_layouts(preset, "omniscenes").values()) == TARGET_DOMAINS["omniscenes"].allocate_layouts("target", 3)


@pytest.fixture(scope="module")
def domain_rooms():
    from experiments.localization import Room

    # Small renders: 64x128 features, a 16x32 network input, one query per band.
    return {name: Room(name, 0, (64, 128), (16, 32), 1, distances=(1, 2), per_distance=1) for name in TARGET_DOMAINS}


def test_rooms_honour_the_domain_rig(domain_rooms):
    for name, room in domain_rooms.items():
        domain = TARGET_DOMAINS[name]
        low, high = domain.rig.height
        heights = [room.reference[2]] + [position[2] for _, position, _ in room.queries]
        assert all(low - 1e-9 <= z <= high + 1e-9 for z in heights), (name, heights)
        assert room.layout in [layout for layout, _, _ in domain.layouts["target"]]
        assert room.scene.style == domain.style
        assert len(room.queries) == 2 and {d for d, _, _ in room.queries} == {1, 2}
        for (delta, position, _), (_, translation) in zip(room.queries, room.query_poses):
            np.testing.assert_allclose(translation, position - room.reference)
            assert delta - 1 < np.linalg.norm(translation) <= delta
        assert (room.depth > 0).all()  # the depth is whole: only the image is masked
        for image in [room.image, room.net_image] + room.query_images:
            assert image.dtype == np.float32 and not (image[image.shape[0] // 2] == 0).all()  # the horizon is seen
            # The first and last rows (colatitude < 5.7° and > 174.3° at 16 rows or more) lie
            # inside every mask's caps.
            top, bottom = image[:1], image[-1:]
            if domain.rig.mask == "polar_caps":
                assert (top == 0).all() and (bottom == 0).all()  # black caps at both poles
            else:  # the robot's dark body at the nadir, nothing at the zenith
                assert 0 < bottom.max() <= 60 / 255 and not (top == 0).all()
    # The tripod is set up anew at every station; the robot's camera has one height per room.
    stanford, omni = domain_rooms["stanford"], domain_rooms["omniscenes"]
    assert len({round(float(z), 6) for z in [stanford.reference[2]] + [p[2] for _, p, _ in stanford.queries]}) > 1
    assert len({round(float(z), 6) for z in [omni.reference[2]] + [p[2] for _, p, _ in omni.queries]}) == 1


def test_network_retrieval_ranks_first_the_view_at_the_query_pose():
    model = make_model("smoke")  # any weights: the case is certain by construction
    variables = jax.jit(lambda key: model.init(key, jnp.zeros((1, 32, 64, 3)), train=False))(jax.random.PRNGKey(0))
    describe = retrieval.make_network_descriptor(model, variables)
    scene = make_scene(5, size="medium", style="target")
    image, depth = render_panorama(scene, sample_camera_positions(scene, 1, seed=0)[0], height=32, width=64)
    config = LocalizationConfig(grid_extent=1.0, grid_size=3, num_yaws=4, map_height=32, map_width=64, top_k=3,
                                retrieval="network")
    world = build_map(image, depth, config, network=describe)
    assert world.descriptors.shape == (36, 2, 16, 16)
    np.testing.assert_allclose(jnp.sqrt(jnp.sum(world.descriptors ** 2, axis=(1, 2, 3))), 1.0, atol=1e-5)
    for k in (0, 13, 16, 35):  # the query is the map's own view k, rendered at its pose
        query = synthesis.synthesize_views(jnp.asarray(image), jnp.asarray(depth), jnp.asarray(world.rotations[k:k + 1]),
                                           jnp.asarray(world.translations[k:k + 1]))[0][0]
        found = retrieve(query, world, config)
        assert len(found) == 3 and found[0] // 4 == k // 4, (k, found)  # its translation first (score 1)
        if k % 4 == 0:  # and that view itself: yaw 0 aligns at shift 0, the smallest
            assert found[0] == k, (k, found)
    with pytest.raises(ValueError, match="needs network="):
        build_map(image, depth, config)
    with pytest.raises(ValueError, match="retrieval must be one of"):
        LocalizationConfig(retrieval="netvlad")


def test_bootstrap_intervals_contain_the_estimate_and_shrink_with_more_queries():
    from experiments.localization import bootstrap_interval, summarize

    rng = np.random.default_rng(0)
    widths = []
    for n in (40, 640):
        hits = (rng.uniform(size=n) < 0.7).astype(float)
        interval = bootstrap_interval(hits, np.mean, num_resamples=500)
        assert interval.low <= interval.mean <= interval.high and interval.mean == hits.mean()
        widths.append(interval.high - interval.low)
        errors = np.where(rng.uniform(size=n) < 0.1, np.inf, rng.exponential(0.05, n))  # 10 % failures: ∞
        median = bootstrap_interval(errors, np.median, groups=np.arange(n) % 8, num_resamples=500)
        assert median.low <= median.mean <= median.high < np.inf
    assert widths[1] < 0.5 * widths[0]  # 16x the queries: about a quarter of the width
    assert bootstrap_interval(np.ones(5)) == (1.0, 1.0, 1.0)
    with pytest.raises(ValueError, match="non-empty"):
        bootstrap_interval([])
    # The table's rows: every metric an interval around its value, per domain and pooled.
    records = [{"method": "ours", "domain": d, "room": r, "depth_mae": 0.1,
                "queries": [{"delta": 1, "success": True, "t_err_m": 0.05 * (i + 1), "R_err_deg": 1.0,
                             "retrieved_nearest": True, "retrieved_top1": i % 2 == 0} for i in range(4)]}
               for d in ("stanford", "omniscenes") for r in range(3)]
    table = summarize(records)
    assert set(table) == {"stanford", "omniscenes", "pooled"} and table["pooled"]["ours"][1]["n"] == 24
    for metric in ("t_err_m", "R_err_deg", "acc_0.1m_5deg", "acc_0.2m_10deg"):
        row = table["pooled"]["ours"][1][metric]
        assert row.low <= row.mean <= row.high


def test_the_library_imports_without_the_extra():
    code = ("import sys; sys.modules['cv2'] = None; sys.modules['pycolmap'] = None\n"
            "import pcal_jax.tasks.localization as loc\n"
            "try:\n    loc.estimate_pose([[0.0, 0.0]] * 30, [[1.0, 0.0, 0.0]] * 30, 8, 16)\n"
            "except ImportError as e:\n    print('ERR', e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         env={**os.environ, "JAX_PLATFORMS": "cpu"})
    assert 'pip install -e ".[localization]"' in out.stdout


def test_smoke_preset_end_to_end_and_resume(tmp_path):
    from experiments import localization

    assert localization.main(["--preset", "smoke", "--out", str(tmp_path), "--no-progress"]) == 0
    lines = (tmp_path / "units.jsonl").read_text().splitlines()
    records = [json.loads(line) for line in lines]
    assert [r["cell"] for r in records] == ["gt_depth/stanford/room0", "no_adaptation/stanford/room0",
                                            "ours/stanford/room0"]
    gt = records[0]
    assert gt["depth_mae"] == 0.0 and len(gt["queries"]) == 2 and gt["num_map_views"] == 18
    for q in gt["queries"]:  # ground-truth depth localizes even the smoke preset's 128x256 masked queries
        assert q["success"] and q["t_err_m"] < 0.2, q
    assert records[1]["depth_mae"] > 0.05  # the source network under the dataset shift is wrong
    table = (tmp_path / "tables.md").read_text()
    assert "paper (real data, OmniScenes)" in table and "| gt_depth | stanford |" in table
    assert "ours − no_adaptation" in table and " [" in table  # intervals beside the values
    assert (tmp_path / "queries.png").stat().st_size > 1000
    # A rerun resumes (nothing to do); another config in the same folder is refused.
    assert localization.main(["--preset", "smoke", "--out", str(tmp_path), "--no-progress"]) == 0
    assert (tmp_path / "units.jsonl").read_text().splitlines() == lines
    with pytest.raises(SystemExit, match="another config"):
        localization.main(["--preset", "smoke", "--out", str(tmp_path), "--no-progress", "--adapt-epochs", "2"])
