"""pcal_jax: test-time calibration of panoramic depth networks in JAX/Flax.

A reimplementation of *Calibrating Panoramic Depth Estimation for Practical Localization
and Mapping* (Kim, Lee, Kim, ICCV 2023). Imports run one way, checked by tests/test_imports.py:
sphere -> stretch / warp / knn / pointcloud / style -> views -> losses -> config -> methods ->
adapt / protocols (README, "Layout").
"""

__version__ = "0.1.0"
