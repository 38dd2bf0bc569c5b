"""Evaluation harness for StreamVGGT-style streaming reconstruction.

Not part of the hub core: nothing under ``streamcache_vggt/*.py`` imports this subpackage. It holds

* :mod:`.scene_renderer` -- deterministic posed RGB-D sequences rendered by vectorised ray casting,
* :mod:`.metrics` -- the benchmarks' metrics (3D reconstruction, video depth, camera pose),
* :mod:`.datasets` -- loaders for 7-Scenes, NRGBD, ETH3D, Bonn, KITTI (depth) and TUM RGB-D, each stating its
  protocol defaults,
* :mod:`.registry` -- name -> loader / metric look-ups used by the runner,
* the runner: :mod:`.config` (one run), :mod:`.protocol`, :mod:`.sequence`, :mod:`.results`, :mod:`.report`,
  :mod:`.distributed` and :mod:`.run` (``run_evaluation``).

The protocol they implement is specified in ``docs/design/evaluation_protocol.md`` (the modules cite its sections as
``evaluation_protocol.md §N``); how to run it is in ``docs/evaluation.md``.
"""

__all__: list[str] = []
