"""Occupancy mapping (pcal_jax.tasks.mapping) against independent truth: the floor plan cut
from the mesh, a per-ray NumPy reference, the mesh itself for collisions; and the navigation
experiment end to end on its smoke preset."""

from __future__ import annotations

import json
import subprocess
import sys

import jax.numpy as jnp
import numpy as np
import pytest
from scipy import ndimage

pytest.importorskip("shapely")

from experiments import navigation  # noqa: E402
from pcal_jax.data.floorplan import make_floorplan  # noqa: E402
from pcal_jax.data.render import render_panorama  # noqa: E402
from pcal_jax.tasks import mapping  # noqa: E402

H, W = 64, 128
CELL = 0.1


@pytest.fixture(scope="module")
def walk():
    """A floor plan, its tour's first 60 poses and the true depth at each (H × W, upright + yaw)."""
    plan = make_floorplan(1)
    agent = mapping.AgentConfig()
    checker = mapping.CollisionChecker(plan.scene.mesh, agent)
    track = mapping.follow(mapping.tour_path(plan.rooms, plan.door_rooms, checker), 0.0, checker, 60)
    config = mapping.MapperConfig(max_range=8.0)
    depths = np.stack([
        render_panorama(plan.scene, np.array([x, y, config.camera_height]), height=H, width=W,
                        rotation=mapping.yaw_rotation(yaw), shading=False)[1]
        for x, y, yaw in track.poses])
    bounds = plan.scene.mesh.bounds
    spec = mapping.grid_for_bounds(bounds[0, :2], bounds[1, :2], CELL)
    truth = mapping.true_map(plan.scene.mesh, spec, config.obstacle_low, config.obstacle_high)
    return plan, track, depths, spec, truth, config


def _map(depths, poses, spec, config):
    return mapping.tri_state(mapping.fuse(jnp.asarray(depths), jnp.asarray(poses, jnp.float32), spec, config))


def _chamfer(image, truth, spec):
    return mapping.chamfer(mapping.occupied_points(image == 1.0, spec), mapping.occupied_points(truth.occupied, spec))


def test_ground_truth_depth_reproduces_the_floor_plan_within_one_cell_where_seen(walk):
    plan, track, depths, spec, truth, config = walk
    image = _map(depths, track.poses, spec, config)
    occupied, free = image == 1.0, image == 0.0
    near = lambda m: ndimage.binary_dilation(m, structure=np.ones((3, 3), bool))  # noqa: E731  (one cell, 8-conn.)
    # Every cell the mapper calls occupied is within one cell of a true obstacle; every cell it
    # calls free is within one cell of true free floor, but for the few inside a table whose
    # floor the camera saw under it and whose top no pixel ray hit (the top is 4 cm thick).
    assert occupied.sum() > 100 and free.sum() > 1000
    assert not np.any(occupied & ~near(truth.occupied))
    wrong_free = free & ~near(truth.inside & ~truth.occupied)
    assert wrong_free.sum() < 0.01 * free.sum()
    furniture = np.zeros(spec.shape, bool)
    centres = spec.centres()
    for o in plan.scene.obstacles:
        furniture |= (centres[..., 0] > o[0]) & (centres[..., 0] < o[2]) & (centres[..., 1] > o[1]) & (centres[..., 1] < o[3])
    assert not np.any(wrong_free & ~furniture)
    # Where the camera saw an obstacle's face (a true obstacle cell next to a cell it mapped
    # free), the map has an obstacle within one cell.
    seen_faces = truth.occupied & near(free)
    assert seen_faces.sum() > 100
    assert np.mean(near(occupied)[seen_faces]) > 0.97
    # The known-free area is part of the floor (the exact polygon area, not the raster's).
    assert 5.0 < mapping.explored_area(image, spec) <= truth.floor_area + 0.1 * np.sum(near(truth.occupied)) * CELL**2


def test_depth_scaled_by_1_1_gives_a_worse_map(walk):
    plan, track, depths, spec, truth, config = walk
    exact, scaled = _map(depths, track.poses, spec, config), _map(depths * 1.1, track.poses, spec, config)
    assert _chamfer(scaled, truth, spec) > _chamfer(exact, truth, spec) + 0.05
    assert mapping.psnr(scaled, truth.image(), truth.inside) < mapping.psnr(exact, truth.image(), truth.inside) - 0.2


def test_the_rasterised_plan_has_the_exact_area_and_slicing_per_body_matters(walk):
    plan, track, depths, spec, truth, config = walk
    raster = truth.occupied.sum() * CELL**2
    assert abs(raster - truth.obstacle_area) < 0.05 * truth.obstacle_area
    # The obstacles: walls of the floor's perimeter plus furniture, never the whole floor
    # (what slicing the combined mesh and filling its outline would give).
    lo, hi = plan.rooms[:, :2].min(0), plan.rooms[:, 2:].max(0)
    assert truth.obstacle_area < 0.5 * np.prod(hi - lo)
    rooms_area = sum((r[2] - r[0]) * (r[3] - r[1]) for r in plan.rooms) + sum(
        (d[2] - d[0]) * (d[3] - d[1]) for d in plan.doors)
    furniture = sum((o[2] - o[0]) * (o[3] - o[1]) for o in plan.scene.obstacles)  # cylinders: their boxes
    assert rooms_area - furniture - 0.5 < truth.floor_area < rooms_area


def test_the_agent_never_passes_through_a_wall():
    plan = make_floorplan(2)
    agent = mapping.AgentConfig()
    checker = mapping.CollisionChecker(plan.scene.mesh, agent)
    rng = np.random.default_rng(0)
    r = plan.rooms[0]
    pose = np.array([(r[0] + r[2]) / 2, (r[1] + r[3]) / 2, 0.0])
    while checker.collides(pose[None, :2])[0]:  # a free start near the room's centre
        pose[:2] += rng.uniform(-0.3, 0.3, 2)
    poses, bumps = [pose], 0
    for action in rng.choice(3, size=400, p=[0.7, 0.15, 0.15]):  # mostly forward: it runs into things
        pose, bumped = mapping.move(pose, int(action), checker)
        poses.append(pose)
        bumps += bumped
    poses = np.stack(poses)
    assert bumps > 10 and np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1).sum() > 15.0
    _assert_never_crosses_the_mesh(plan.scene.mesh, poses, agent.radius)


def _assert_never_crosses_the_mesh(mesh, poses, radius):
    for z in (0.3, 0.9, 1.4):  # against the mesh itself: no move crosses a surface ...
        a, b = poses[:-1, :2], poses[1:, :2]
        step = np.linalg.norm(b - a, axis=1)
        moved = step > 0
        origins = np.column_stack([a[moved], np.full(moved.sum(), z)])
        directions = np.column_stack([(b - a)[moved] / step[moved, None], np.zeros(moved.sum())])
        locations, ray_index, _ = mesh.ray.intersects_location(origins, directions, multiple_hits=False)
        crossed = np.linalg.norm(locations[:, :2] - origins[ray_index, :2], axis=1) < step[moved][ray_index]
        assert not crossed.any()
        # ... and the body (a cylinder of the agent's radius) never overlaps one.
        _, distance, _ = mesh.nearest.on_surface(np.column_stack([poses[:, :2], np.full(len(poses), z)]))
        assert distance.min() >= radius - 1e-6


def _reference_evidence(depth, pose, spec, config):
    """Per-ray, per-sample NumPy loop over the DESIGN.md §2 conventions, written independently."""
    h, w = depth.shape
    shape = spec.shape + (config.height_bins,)
    evidence, hits, frees = np.zeros(shape), np.zeros(shape, bool), np.zeros(shape, bool)
    slice_height = (config.obstacle_high - config.obstacle_low) / config.height_bins
    c, s = np.cos(pose[2]), np.sin(pose[2])
    for y in range(h):
        for x in range(w):
            d = float(depth[y, x])
            if d <= 0:
                continue
            u, v = ((x + 0.5) / w - 0.5) * 2 * np.pi, ((y + 0.5) / h - 0.5) * np.pi
            ray = np.array([np.cos(v) * np.sin(u), np.cos(v) * np.cos(u), -np.sin(v)])
            ray = np.array([c * ray[0] - s * ray[1], s * ray[0] + c * ray[1], ray[2]])
            centre = np.array([pose[0], pose[1], config.camera_height])

            def cell(p):  # (i, j, slice); points below the band count for the lowest slice
                i, j = int(np.floor((p[0] - spec.origin[0]) / spec.cell)), int(np.floor((p[1] - spec.origin[1]) / spec.cell))
                k = min(max(int(np.floor((p[2] - config.obstacle_low) / slice_height)), 0), config.height_bins - 1)
                return (i, j, k) if 0 <= i < spec.shape[0] and 0 <= j < spec.shape[1] else None

            end = centre + ray * d
            if d <= config.max_range and config.obstacle_low <= end[2] <= config.obstacle_high and cell(end):
                hits[cell(end)] = True
            for k in range(config.num_samples):
                r = (k + 0.5) * config.ray_step
                p = centre + ray * r
                if r < d and r <= config.max_range and 0.0 <= p[2] <= config.obstacle_high and cell(p):
                    frees[cell(p)] = True
    evidence[frees] = config.free_logodds
    evidence[hits] = config.hit_logodds
    return evidence


def test_the_jit_update_matches_a_per_ray_reference_and_does_not_retrace():
    rng = np.random.default_rng(3)
    spec = mapping.GridSpec((-1.55, -1.3), 0.25, (12, 10))
    config = mapping.MapperConfig(max_range=2.5, ray_step=0.1, camera_height=0.9, height_bins=3)
    depths = rng.uniform(0.3, 3.2, size=(3, 4, 8)).astype(np.float32)
    depths[:, 0, 0] = 0.0  # no depth
    poses = np.array([[0.1, -0.2, 0.7], [0.4, 0.3, -2.0], [-0.3, 0.1, 3.0]], np.float32)
    state = mapping.empty_map(spec, config)
    expected = np.zeros(spec.shape + (3,))
    observed = np.zeros(spec.shape, bool)
    before = mapping.update._cache_size()
    for t in range(3):
        # A fresh but equal config each step: static arguments compare by value, no retrace.
        state = mapping.update(state, jnp.asarray(depths[t]), jnp.asarray(poses[t]), spec,
                               mapping.MapperConfig(max_range=2.5, ray_step=0.1, camera_height=0.9, height_bins=3))
        ref = _reference_evidence(depths[t], poses[t].astype(np.float64), spec, config)
        expected = np.clip(expected + ref, -config.clamp, config.clamp)
        observed |= (ref != 0).any(axis=-1)
        np.testing.assert_allclose(np.asarray(state.logodds), expected, atol=1e-5)
        np.testing.assert_array_equal(np.asarray(state.observed), observed)
    assert mapping.update._cache_size() - before == 1
    assert (expected > 0).any() and (expected < 0).any()
    fused = mapping.fuse(jnp.asarray(depths), jnp.asarray(poses), spec, config)
    np.testing.assert_allclose(np.asarray(fused.logodds), expected, atol=1e-5)


def test_map_metrics_on_known_cases():
    spec = mapping.GridSpec((0.0, 0.0), 1.0, (3, 2))
    truth = np.array([[1, 0], [0, 0], [0, 1]], np.float32)
    estimate = np.array([[1, 0.5], [0, 0], [1, 0]], np.float32)  # one unknown, one cell off
    assert mapping.psnr(estimate, truth) == pytest.approx(10 * np.log10(6 / (0.25 + 1 + 1)))
    a = mapping.occupied_points(truth == 1, spec)
    b = mapping.occupied_points(estimate == 1, spec)
    assert mapping.chamfer(a, b) == pytest.approx(0.5 + 0.5)  # (0 + 1) / 2 each way
    assert mapping.explored_area(estimate, spec) == 3.0
    assert mapping.chamfer(a, np.zeros((0, 2))) == float("inf")


def test_the_core_imports_without_shapely():
    code = ("import sys; sys.modules['shapely'] = None\n"
            "from pcal_jax.tasks import mapping\n"
            "try:\n    mapping.footprint(None, 0.0, 1.0)\nexcept ImportError as e:\n    print('needs', e)\n")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert out.returncode == 0, out.stderr
    assert "needs ground-truth floor plans need shapely" in out.stdout


def test_navigation_smoke_end_to_end_and_resume(tmp_path, capsys):
    # no_adaptation only: compiling an adapting method's step costs ~1 min on this CPU (the
    # calibration goes through the library's run_protocol, tested in test_protocols).
    args = ["--preset", "smoke", "--methods", "no_adaptation", "--steps", "10", "--explore-steps", "30",
            "--out", str(tmp_path), "--no-progress"]
    assert navigation.main(args) == 0
    lines = (tmp_path / "units.jsonl").read_text().splitlines()
    records = {r["cell"]: r for r in map(json.loads, lines)}
    assert set(records) == {"plan1/gt_depth", "plan1/no_adaptation", "plan1/explore/gt_depth",
                            "plan1/explore/no_adaptation"}
    assert records["plan1/no_adaptation"]["calibration_steps"] == 0
    for name in ("gt_depth", "no_adaptation"):  # each agent's own episode, scored on the truth
        r = records[f"plan1/explore/{name}"]
        assert r["task"] == "explore" and r["steps"] == 30 and isinstance(r["collisions"], int)
        assert 0 < r["explored_area_half_m2"] <= r["explored_area_m2"] <= r["floor_area_m2"]
    assert records["plan1/explore/gt_depth"]["depth_mae_after_calibration"] == 0.0
    assert records["plan1/explore/gt_depth"]["explored_area_m2"] > records["plan1/explore/gt_depth"]["explored_area_half_m2"]
    # The reference map equals itself; the network's map does not.
    assert records["plan1/gt_depth"]["chamfer_gt_depth_m"] == 0.0
    assert records["plan1/no_adaptation"]["chamfer_gt_depth_m"] > 0.0
    assert records["plan1/no_adaptation"]["psnr_gt_depth"] < 100
    table = (tmp_path / "table.md").read_text()
    assert "The paper's numbers" in table and "| No Adaptation | 28.42 | 7822 | 7.27 |" in table
    assert "Table B.1 (a) layout: exploration" in table and "Table B.1 (b) layout" in table
    assert (tmp_path / "maps.png").stat().st_size > 1000 and (tmp_path / "explore_maps.png").stat().st_size > 1000
    before = (tmp_path / "units.jsonl").read_bytes()
    capsys.readouterr()
    assert navigation.main(args) == 0
    assert "4 already done, 0 to run" in capsys.readouterr().out
    assert (tmp_path / "units.jsonl").read_bytes() == before
    # A torn last line (a crash mid-append) is dropped and only that unit reruns.
    (tmp_path / "units.jsonl").write_bytes(b"".join(before.splitlines(True)[:-1]) + b'{"cell": "plan1/expl')
    assert navigation.main(args) == 0
    assert "3 already done, 1 to run" in capsys.readouterr().out
    for changed in (["--steps", "11"], ["--explore-steps", "31"]):
        with pytest.raises(SystemExit, match="another config"):
            navigation.main(args + changed)
    # The exploration's fields leave the fixed task's hash alone (and the other way round).
    config = navigation.get_config("smoke")
    assert navigation.config_hash(config, "fixed") == navigation.config_hash(config.replace(explore_steps=50), "fixed")
    assert navigation.config_hash(config, "explore") == navigation.config_hash(config.replace(steps=50), "explore")


# ---------------------------------------------------------------------------------- exploration


def test_frontier_cells_and_clusters_match_brute_force_definitions():
    rng = np.random.default_rng(7)
    image = rng.choice(np.array([0.0, 0.5, 1.0], np.float32), size=(23, 17), p=[0.5, 0.3, 0.2])
    image[:8, :8] = 0.0  # a free block with unknown around it: a long frontier
    nx, ny = image.shape
    expected = np.zeros(image.shape, bool)
    for i in range(nx):
        for j in range(ny):
            neighbours = [(i + di, j + dj) for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1))
                          if 0 <= i + di < nx and 0 <= j + dj < ny]
            expected[i, j] = image[i, j] == 0.0 and any(image[a, b] == 0.5 for a, b in neighbours)
    frontier = mapping.frontier_cells(image)
    np.testing.assert_array_equal(frontier, expected)
    assert 10 < expected.sum() < expected.size
    # Clusters: 8-connected components by a flood fill, those of >= 3 cells kept.
    labels = mapping.frontier_clusters(frontier, 3)
    seen, kept = np.zeros(image.shape, bool), np.zeros(image.shape, bool)
    for i, j in zip(*np.nonzero(expected)):
        if seen[i, j]:
            continue
        stack, component = [(i, j)], []
        seen[i, j] = True
        while stack:
            a, b = stack.pop()
            component.append((a, b))
            for da in (-1, 0, 1):
                for db in (-1, 0, 1):
                    c, d = a + da, b + db
                    if 0 <= c < nx and 0 <= d < ny and expected[c, d] and not seen[c, d]:
                        seen[c, d] = True
                        stack.append((c, d))
        if len(component) >= 3:
            for a, b in component:
                kept[a, b] = True
            assert len({labels[a, b] for a, b in component}) == 1  # one label per component
    np.testing.assert_array_equal(labels > 0, kept)
    with pytest.raises(ValueError, match="map image"):
        mapping.frontier_cells(np.zeros((3, 3, 2)))


def test_the_planner_avoids_inflated_obstacles_and_reaches_the_target():
    spec = mapping.GridSpec((0.0, 0.0), 0.1, (40, 30))
    image = np.zeros(spec.shape, np.float32)
    image[20, :] = 1.0  # a wall across the map at x = 2.05 m ...
    image[20, 12:20] = 0.0  # ... with a 0.8 m door
    image[25:, :] = 0.5  # unknown beyond x = 2.5 m: traversable
    config, radius = mapping.ExploreConfig(), 0.18
    costs = mapping.planning_costs(image, spec, radius=radius, config=config)
    start, target = (5, 3), (35, 26)
    candidates = np.zeros(spec.shape, bool)
    candidates[target] = True
    goal, path = mapping.plan(costs, start, candidates)
    assert goal == target and tuple(path[0]) == start and tuple(path[-1]) == target
    assert np.abs(np.diff(path, axis=0)).max() == 1  # 8-connected steps
    centres = spec.centres()
    walls = centres[image == 1.0]
    on_path = centres[path[:, 0], path[:, 1]]
    clearance = np.linalg.norm(on_path[:, None] - walls[None], axis=-1).min(axis=1)
    assert clearance.min() > radius + config.margin  # every cell of the path keeps off the inflated wall
    crossing = path[path[:, 0] == 20]
    assert len(crossing) and np.all((crossing[:, 1] >= 12) & (crossing[:, 1] < 20))  # through the door
    # The nearest of two targets; none reachable once the door is shut.
    candidates[8, 3] = True
    assert mapping.plan(costs, start, candidates)[0] == (8, 3)
    assert mapping.plan(costs, start, candidates, keep=target)[0] == target
    shut = image.copy()
    shut[20, :] = 1.0
    only_far = np.zeros(spec.shape, bool)
    only_far[target] = True
    assert mapping.plan(mapping.planning_costs(shut, spec, radius=radius, config=config), start, only_far) == (None, None)
    with pytest.raises(ValueError, match="start"):
        mapping.plan(costs, (20, 0), candidates)
    # Steering: facing +y (yaw 0); a path ahead, to the right (+x), to the left (-x).
    pose = np.array([1.0, 1.0, 0.0])
    step = lambda d: mapping.action_toward(pose, pose[:2] + np.outer(np.linspace(0.1, 1.0, 10), d),  # noqa: E731
                                           turn_deg=30.0, lookahead=0.3)
    assert (step([0.0, 1.0]), step([1.0, 0.0]), step([-1.0, 0.0])) == (0, 2, 1)


@pytest.fixture(scope="module")
def exploring():
    """A ground-truth-depth frontier agent's 60 steps on floor plan 1 at 16 × 32."""
    plan = make_floorplan(1)
    checker = mapping.CollisionChecker(plan.scene.mesh, mapping.AgentConfig())
    config = mapping.MapperConfig(max_range=3.2)
    bounds = plan.scene.mesh.bounds
    spec = mapping.grid_for_bounds(bounds[0, :2], bounds[1, :2], CELL)
    truth = mapping.true_map(plan.scene.mesh, spec, config.obstacle_low, config.obstacle_high)
    render = mapping.PanoramaCache(plan.scene, height=16, width=32, camera_height=config.camera_height)
    start = np.append(mapping.open_point(plan.rooms, checker), 0.0)
    run = lambda steps, prefix=None: mapping.explore(render, checker, start, lambda images, depths: depths,  # noqa: E731
                                                     steps=steps, spec=spec, mapper=config, prefix=prefix)[0]
    return plan, checker, spec, truth, config, run, run(60)


def test_a_ground_truth_depth_explorer_gains_area_and_never_passes_through_a_wall(exploring):
    plan, checker, spec, truth, config, run, episode = exploring
    poses = episode.trajectory.poses
    free = truth.inside & ~truth.occupied
    half = mapping.explored_on_truth(episode.depths[:30], poses[:30], spec, config, free)
    full = mapping.explored_on_truth(episode.depths, poses, spec, config, free)
    assert 0 < half < full <= truth.floor_area
    assert np.linalg.norm(np.diff(poses[:, :2], axis=0), axis=1).sum() > 3.0  # it went somewhere
    # Positions against the true footprint (shapely distance, not the checker's predicate) ...
    shapely = pytest.importorskip("shapely")
    distance = shapely.distance(checker.obstacles, shapely.points(poses[:, :2]))
    assert distance.min() >= checker.config.radius - 1e-9
    # ... and every move against the mesh itself; a collision leaves the pose where it was.
    _assert_never_crosses_the_mesh(plan.scene.mesh, poses, checker.config.radius)
    stuck = episode.trajectory.collisions
    np.testing.assert_array_equal(poses[1:][stuck], poses[:-1][stuck])


def test_an_exploration_resumed_from_its_prefix_is_the_same_episode(exploring):
    plan, checker, spec, truth, config, run, episode = exploring
    prefix = run(25)
    resumed = run(60, prefix)
    for name in ("poses", "odometry", "actions", "collisions"):
        np.testing.assert_array_equal(getattr(resumed.trajectory, name), getattr(episode.trajectory, name))
    np.testing.assert_array_equal(resumed.predicted, episode.predicted)
    assert not np.array_equal(episode.trajectory.odometry, episode.trajectory.poses)  # odometry is noisy


@pytest.mark.parametrize("make, message", [
    (lambda: mapping.AgentConfig(radius=0.0), r"AgentConfig\.radius must be a positive .*got 0\.0"),
    (lambda: mapping.AgentConfig(substeps=2.5), r"AgentConfig\.substeps must be a positive integer .*got 2\.5"),
    (lambda: mapping.AgentConfig(forward_sigma=(0.01, -0.1)), r"AgentConfig\.forward_sigma\[1\] must be .*>= 0"),
    (lambda: mapping.MapperConfig(max_range=float("nan")), r"MapperConfig\.max_range"),
    (lambda: mapping.MapperConfig(height_bins=True), r"MapperConfig\.height_bins must be a positive integer"),
    (lambda: mapping.MapperConfig(free_logodds=0.0), r"MapperConfig\.free_logodds must be .*< 0.*got 0\.0"),
    (lambda: mapping.ExploreConfig(reach="far"), r"ExploreConfig\.reach .*got 'far'"),
    (lambda: mapping.ExploreConfig(margin=-0.01), r"ExploreConfig\.margin must be .*>= 0"),
    (lambda: mapping.ExploreConfig(replan_every=0), r"ExploreConfig\.replan_every must be a positive integer"),
])
def test_mapping_configs_name_the_bad_field(make, message):
    with pytest.raises(ValueError, match=message):
        make()
