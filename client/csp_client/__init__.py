"""The thin robot client: asynchronous chunk execution between a policy server and a robot.

Modules, one job each:

========================  ===========================================================
``messages``              PolicySpec / Chunk / ReplyError (no protobuf)
``transport``             PolicyTransport protocol + BackgroundTransport plumbing
``transports.grpc_transport`` / ``zenoh_transport`` / ``inprocess``  the links
``transports.wire``       field mapping to csp.v1 messages via ``csp_protos.codec``
``faults``                FaultInjector: latency / jitter / loss / partition wrapper
``scheduler``             ChunkScheduler: tick alignment, request threshold, retries
``merges``                replace / crossfade / ACT ensemble / spectral merges
``safety``                SafetyFilter: limits, workspace, watchdog, starvation ramp
``loop``                  ControlLoop: the control thread, per-episode results
``recorder``              rollouts in the dataset layout (csp_core.dataset)
``robots.{base,mock,sim,panda}``  the robot interface and its implementations
``policies``              stand-in policies for the in-process transport
``runner`` / ``cli`` / ``demo``  csp-client, and the demo entry point
========================  ===========================================================

Nothing here imports torch; mujoco only through ``robots.sim`` / ``policies.SimExpertPolicy``;
grpcio / zenoh only through their transports; franky / panda-python only in ``robots.panda``
backends, when they are created.
"""
