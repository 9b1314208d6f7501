"""The daemon, ``prismdepth run``: camera -> band sync -> per-band depth -> fuse -> publish.

* :mod:`~prismdepth.runtime.daemon` -- start-up, signals, reload, shutdown, systemd notify;
* :mod:`~prismdepth.runtime.pipeline` -- the capture thread, the workers, fusion, publishing;
* :mod:`~prismdepth.runtime.bandsync` -- LED switching between frames, each frame's band;
* :mod:`~prismdepth.runtime.leds` -- the LEDs through gpiozero;
* :mod:`~prismdepth.runtime.camera` -- the camera seam and the Pi camera (picamera2);
  :mod:`~prismdepth.runtime.replay` -- a capture set played as a camera;
* :mod:`~prismdepth.runtime.outlet` -- Zenoh: session, keys, publishers;
* :mod:`~prismdepth.runtime.config` -- the config file; :mod:`~prismdepth.runtime.sdnotify`,
  :mod:`~prismdepth.runtime.cpulatency` -- systemd and CPU glue.

It never imports calibration, the optical model, the simulator or the baselines: it is handed
its camera (the simulated one by the command line) (``daemon/docs/daemon.md``).
"""
