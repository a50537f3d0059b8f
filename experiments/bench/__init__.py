"""``python -m experiments.bench``: how fast calibration runs, and why (writes BENCHMARKS.md).

``cli`` parses the flags and runs the sections; ``runner`` runs each measurement in a fresh
child process. The studies, each a task (child side), a plan (which children) and a
renderer (markdown): ``step`` (step, scaling, devices, adapt), ``knn`` (knn, subsample),
``network`` (xla, torch, maxpool, ynn, remat). Shared: ``presets``, ``inputs``, ``timing``,
``profile`` (XLA profile attribution), ``render``; ``torch_unet`` is the PyTorch reference
UNet; ``lib`` is the one place the core adaptation / loss / kNN APIs are called.
"""
