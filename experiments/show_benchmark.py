"""Show the embedded benchmark: RGB and depth panoramas per split and per shift, as one PNG.

    python -m experiments.show_benchmark --preset smoke --out results/benchmark.png

Rows: the five splits (source_train, source_val, target, large, small), then the ten shifts
of DESIGN.md §5 applied to their split. Each row shows ``--columns`` panoramas, taken from
different scenes where the split has them, as RGB and depth side by side. Depth is drawn
on one fixed scale, 0–10 m (the metrics' clamp), so scene sizes compare across rows.
"""

from __future__ import annotations

import argparse
import io as _io
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from pcal_jax import io
from pcal_jax.data import load_splits
from pcal_jax.shifts import SHIFTS, apply_shift


def pick(split, columns: int) -> np.ndarray:
    """Indices of ``columns`` panoramas, one per scene first, then repeating scenes."""
    first = [int(np.flatnonzero(split.scene_ids == s)[0]) for s in split.scenes()]
    rest = [i for i in range(len(split)) if i not in first]
    return np.asarray((first + rest)[:columns])


def make_figure(splits, *, columns: int = 3, seed: int = 0, max_depth: float = 10.0) -> Figure:
    """A matplotlib Figure of the benchmark grid (see module docstring); made without pyplot, so
    no backend is chosen or changed."""
    rows = [(name, split) for name, split in splits.items()]
    rows += [(f"{name} ({shift.split})", apply_shift(name, splits, seed=seed)) for name, shift in SHIFTS.items()]
    fig = Figure(figsize=(4.0 * columns, 1.15 * len(rows)))
    axes = fig.subplots(len(rows), 2 * columns, squeeze=False)
    for r, (label, split) in enumerate(rows):
        chosen = pick(split, columns)
        for c in range(columns):
            ax_rgb, ax_depth = axes[r, 2 * c], axes[r, 2 * c + 1]
            for ax in (ax_rgb, ax_depth):
                ax.set_xticks([])
                ax.set_yticks([])
            if c >= len(chosen):
                ax_rgb.axis("off")
                ax_depth.axis("off")
                continue
            i = chosen[c]
            ax_rgb.imshow(np.clip(split.images[i], 0, 1), interpolation="nearest")
            ax_depth.imshow(split.depths[i], cmap="turbo", vmin=0.0, vmax=max_depth, interpolation="nearest")
            if r == 0:
                ax_rgb.set_title(f"RGB {c + 1}", fontsize=8)
                ax_depth.set_title(f"depth {c + 1} (0–{max_depth:g} m)", fontsize=8)
        axes[r, 0].set_ylabel(label, rotation=0, ha="right", va="center", fontsize=8)
    fig.tight_layout(pad=0.3, h_pad=0.2, w_pad=0.2)
    return fig


def main(argv=None) -> Path:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--preset", default="smoke", help="data preset (smoke | default | paper)")
    parser.add_argument("--out", default="results/benchmark.png", help="output PNG path")
    parser.add_argument("--cache-dir", default=None, help="data cache (default $PCAL_CACHE or <repo>/.cache/data)")
    parser.add_argument("--columns", type=int, default=3, help="panoramas per row")
    parser.add_argument("--seed", type=int, default=0, help="seed of the random shifts")
    args = parser.parse_args(argv)
    splits = load_splits(args.preset, cache_dir=args.cache_dir, progress=True)
    fig = make_figure(splits, columns=args.columns, seed=args.seed)
    buffer = _io.BytesIO()
    fig.savefig(buffer, format="png", dpi=110)
    out = io.atomic_write_bytes(args.out, buffer.getvalue())
    for name, split in splits.items():
        print(f"{name:13s} {len(split):5d} panoramas, {len(split.scenes()):4d} scenes, "
              f"depth mean {split.depths.mean():5.2f} m max {split.depths.max():5.2f} m, image mean {split.images.mean():.3f}")
    print(f"wrote {out}")
    return out


if __name__ == "__main__":
    main()
