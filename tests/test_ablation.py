"""The loss ablation (Table B.2) end to end on the smoke preset, against direct computations."""

import json

import numpy as np
import pytest

from experiments import ablation
from pcal_jax import adapt, metrics
from pcal_jax.methods import get_method
from pcal_jax.protocols import split_scene


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("ablation")
    patch = pytest.MonkeyPatch()
    # Two rows keep it short: the source network, and one of our losses alone.
    patch.setattr(ablation, "LOSSES", (("No Adaptation", "no_adaptation", {}),
                                       ("Normal", "ours", {"stretch_weight": 0.0, "chamfer_weight": 0.0})))
    configs = []  # (method, AdaptConfig) of every step the ablation builds (the real make_adapter runs)
    make_adapter = adapt.make_adapter

    def recording_make_adapter(method, model, config, **kwargs):
        configs.append((method.name, config))
        return make_adapter(method, model, config, **kwargs)

    patch.setattr(ablation.adapt, "make_adapter", recording_make_adapter)
    try:
        table = ablation.main(["--preset", "smoke", "--out", str(out), "--no-progress"])
    finally:
        patch.undo()
    return out, table, configs


def test_ablation_writes_ours_beside_the_papers_table(run):
    out, table, configs = run
    saved = json.loads((out / "ablation.json").read_text())
    assert saved["mae"] == table and set(table) == {"target", "large"}
    # The budget of the sweep's offline_10pct cells: the smoke preset's N_aug for that protocol
    # (2), not the protocol's own 10, so Table B.2's rows are the sweep's cells on one room.
    cell_config = ablation.Runner(ablation.get_config("smoke"), out, progress=False).adapter("ours", "offline_10pct")[1]
    ours = [config for name, config in configs if name == "ours"]
    assert cell_config.views.num_views == 2 and len(ours) == 2 and all(c == cell_config for c in ours)
    assert saved["num_views"] == 2
    text = (out / "ablation.md").read_text()
    assert "paper (real data, OmniScenes): Room 5" in text and "0.2699" in text  # the paper's Normal, Room 5
    assert "| Normal |" in text and "| No Adaptation |" in text
    for room in table.values():
        assert set(room) == {"No Adaptation", "Normal"} and all(np.isfinite(v) for v in room.values())


def test_no_adaptation_row_is_the_source_network_on_the_held_out_images(run):
    out, table, _ = run
    saved = json.loads((out / "ablation.json").read_text())
    runner = ablation.Runner(ablation.get_config("smoke"), out, progress=False)
    kinds = {split_name: kind for split_name, _, _, kind in ablation.ROOMS}
    for split_name, room in saved["rooms"].items():
        split = runner.splits[split_name]
        # The paper's rooms are OmniScenes rooms: the room is chosen among the split's rooms of the
        # paper's kind where there are any (the smoke large split has no wedding hall: all rooms).
        candidates = ablation.rooms_of_kind(runner, split_name, kinds[split_name])
        domain = split.dataset_names.index(kinds[split_name][0])
        assert all((split.dataset_ids[split.scene_ids == r] == domain).all() for r in candidates)
        assert bool(candidates) == (split_name == "target")
        room_mae = ablation.typical_room(runner, split, candidates)[1]
        assert set(room_mae) == (set(candidates) or set(split.scene_ids.tolist()))
        assert room == sorted(room_mae, key=lambda r: (room_mae[r], r))[(len(room_mae) - 1) // 2]
        index = np.flatnonzero(split.scene_ids == room)
        _, eval_local = split_scene(len(index), 0.10, np.random.default_rng(0))  # the protocol's own split rule
        source = adapt.make_adapter(get_method("no_adaptation"), runner.model, runner.config.adapt).init(
            runner.variables)
        pred = np.asarray(runner.predict(source, split.images[index[eval_local]]))
        expected = metrics.aggregate(metrics.batch_depth_metrics(pred, split.depths[index[eval_local]]))["MAE"]
        np.testing.assert_allclose(table[split_name]["No Adaptation"], expected, rtol=1e-5)
