"""Real-time serving (issue 22): ``cablepose serve``, a streaming estimator behind a packet interface.

- :mod:`cablepose.serve.protocol`: the binary packets and the JSON lines (docs/serve.md);
- :mod:`cablepose.serve.estimator`: :class:`StreamEstimator`, causal per-sample DK (or the
  fixed-lag window) with the offline trust checks, latency compensation and a time budget;
- :mod:`cablepose.serve.server`: the packet rules and the UDP / JSON-lines loops;
- :mod:`cablepose.serve.client`: :class:`ServeClient`, a UDP client.

Layer: above the solvers, smoothing, io and calibration packages, below config / pipeline / cli.
"""
