"""Downstream uses of calibrated panoramic depth (DESIGN.md §9).

Each task is a subpackage that may need an optional extra: ``localization`` (map-free
localization, ``pip install -e ".[localization]"``) and ``mapping`` (occupancy maps for
navigation; its ground-truth floor plans need ``pip install -e ".[navigation]"``).
"""
