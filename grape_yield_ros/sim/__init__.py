"""Synthetic RGB-D grape scenes with ground truth (issue 3).

``generate.simulate`` is the entry point used by ``grape-yield simulate``: scenes
(:mod:`.scenes`, :mod:`.bunch`) are ray-cast per camera (:mod:`.raycast`), turned into a
ToF frame and a colour image (:mod:`.render`, :mod:`.shade`) and written as a sensor bag
with ``OUT.truth.json`` beside it. Parameters: :class:`.config.SimParams`.
"""
