"""Watching a run in Rerun (issue 17): a live 3D view, and every run recorded for replay.

* :mod:`orchestration.viewer.node`: the viewer node, sans I/O: messages in, drawing calls out through a
  small :class:`~orchestration.viewer.node.Sink` (testable without Rerun);
* :mod:`orchestration.viewer.rerun_sink`: the sink that draws with the Rerun SDK (native viewer, web
  viewer, ``.rrd`` file), the blueprint, reading an ``.rrd`` back, analytics off;
* :mod:`orchestration.viewer.replay`: a recorded run database into an ``.rrd``;
* :mod:`orchestration.viewer.launch`: what the cluster launcher needs to start and stop a viewer process;
* ``python -m orchestration.viewer``: the shell (``live`` against a cluster, ``view`` a run database).

Rerun (``rerun-sdk``) is an optional extra (``pip install -e '.[view]'``): nothing here imports
it until a sink is opened.
"""
