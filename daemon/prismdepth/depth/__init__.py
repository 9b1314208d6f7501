"""The run-time depth path, stage by stage, each taking arrays and returning arrays.

band frame -> :mod:`~prismdepth.depth.rectify` (both halves row-aligned from the tables)
-> :mod:`~prismdepth.depth.candidates` (recognisable points) -> :mod:`~prismdepth.depth.match`
(the row search, its kernels in :mod:`~prismdepth.depth.corr`) -> :mod:`~prismdepth.depth.lookup`
((u, v, disparity) -> (X, Y, Z)) = :mod:`~prismdepth.depth.band` (one band frame);
then per R/G/B cycle :mod:`~prismdepth.depth.cycle`: :mod:`~prismdepth.depth.fuse` and
:mod:`~prismdepth.depth.edges`; :mod:`~prismdepth.depth.nearest` finds the nearest object.
The three find their neighbours in the cells of :mod:`~prismdepth.depth.buckets`.
Every setting is in :mod:`~prismdepth.depth.params`.

It reads the tables (:mod:`prismdepth.formats.tables`) and never imports calibration, the
optical model, the simulator or the baselines (``daemon/docs/depth.md``).
"""
