"""The interchange formats: what crosses a process or a file boundary.

* :mod:`~prismdepth.formats.bands` -- the three bands, their order and colour channels;
* :mod:`~prismdepth.formats.capture` -- capture sets, ``prismdepth.capture/1``;
* :mod:`~prismdepth.formats.tables` -- calibration table sets, ``prismdepth.tables/1``;
* :mod:`~prismdepth.formats.depthfile` -- the offline depth file (``prismdepth depth --out FILE.npz``);
* :mod:`~prismdepth.formats.wire` -- the Zenoh payload, ``prismdepth.points/1``;
* :mod:`~prismdepth.formats.atomic` -- writing any of them so a crash never leaves half a set.

Nothing here imports the rest of prismdepth (but :mod:`prismdepth.errors`): every other
part may use the formats, and the formats depend on none of them (``daemon/docs/formats.md``).
"""
