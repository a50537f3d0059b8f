"""Protocols: offline splits, padded batches, and the one place a protocol changes the config."""

import numpy as np

from pcal_jax.config import AdaptConfig
from pcal_jax.protocols import PROTOCOLS, padded_batches, split_scene


def test_offline_split_and_padding():
    rng = np.random.default_rng(0)
    adapt_idx, eval_idx = split_scene(20, 0.05, rng)
    assert len(adapt_idx) == 1 and len(eval_idx) == 19 and not set(adapt_idx) & set(eval_idx)
    adapt_idx, eval_idx = split_scene(20, 0.10, rng)
    assert len(adapt_idx) == 2
    batches = list(padded_batches(np.arange(5), 4))
    assert [list(b) for b, _ in batches] == [[0, 1, 2, 3], [4, 4, 4, 4]]
    assert [list(w) for _, w in batches][1] == [1, 0, 0, 0]


def test_protocols_set_the_papers_n_aug():
    config = AdaptConfig()
    assert PROTOCOLS["offline_5pct"].adapt_config(config).views.num_views == 20
    assert PROTOCOLS["offline_10pct"].adapt_config(config).views.num_views == 10
    assert PROTOCOLS["online"].adapt_config(config) is config
    assert not PROTOCOLS["continual"].reset_per_scene
