"""Data in and out: LeRobotDataset v3.0, browser-playable video, Rerun logging.

Torch-free and shared by the sim, the trainer, the client and ``csp-data``, so it lives in
the core beside the HDF5 layout (:mod:`csp_core.dataset`) it converts to and from. Each
module imports its own dependency (the ``data`` extra: pyarrow, PyAV; the ``viz`` extra:
rerun-sdk) and nothing here is imported by ``import csp_core``:

* :mod:`csp_core.formats.video` - one H.264/AV1 MP4 writer and a frame-accurate reader;
* :mod:`csp_core.formats.lerobot` - the LeRobot v3.0 directory, written and read;
* :mod:`csp_core.formats.convert` - HDF5 <-> v3, and drop-in readers/writers for both;
* :mod:`csp_core.formats.rerun_log` - Rerun logging that never blocks a control loop.

The server's MCAP recorder is :mod:`csp_server.recorder` (it needs the csp.v1 protobufs,
which the core does not import); ``csp-data`` (:mod:`csp_data`) is the command line.
"""
