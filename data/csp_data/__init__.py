"""``csp-data``: datasets in and out, and what happened on the server, seen again.

Its own folder beside the other parts because it is a tool over all of them: the formats it
converts and shows live in :mod:`csp_core.formats` (torch-free, shared with the sim, the
trainer and the client), the MCAP recordings it replays are written by
:mod:`csp_server.recorder`, and replay is a gRPC client of the server (:mod:`csp_protos`).

* :mod:`csp_data.cli` - ``csp-data convert | view | replay | info``;
* :mod:`csp_data.replay` - read MCAP recordings, re-send them, compare the actions;
* :mod:`csp_data.view` - a dataset (either format) or a recording in Rerun, or an ``.rrd``.
"""
