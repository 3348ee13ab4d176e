"""The thin robot client: asynchronous chunk execution between a policy server and a robot.

Modules, one job each:

========================  ===========================================================
``messages``              Ticket / Request / Chunk / ReplyError; the contract's types
``link``                  the Link interface (open / send / close) and LinkEvents
``mailbox``               Mailbox: the slot, pending tickets, link state; the loop's side
``transports.grpc_link`` / ``zenoh_link`` / ``inprocess``  the links
``transports.wire``       requests and replies <-> csp.v1 messages via ``csp_protos.codec``
``faults``                FaultyLink: latency / jitter / loss / partition link decorator
``failover``              FailoverLink: several servers, the next one when the link is down
``scheduler``             ChunkScheduler: tick alignment, request threshold, retries
``merges``                replace / crossfade / ACT ensemble / spectral merges
``safety``                SafetyFilter: limits, workspace, watchdog, starvation ramp
``loop``                  ControlLoop: the control thread, one episode in named steps
``subscribers``           what watches an episode: counters, recording, hooks
``results``               EpisodeResult, the run's summary
``recorder``              rollouts in the dataset layout (csp_core.dataset)
``robots.{base,mock,sim,panda}``  the robot interface and its implementations
``policies``              stand-in policies for the in-process link
``options``               ClientOptions: every csp-client setting, the source of its flags
``runner`` / ``cli`` / ``demo``  csp-client, and the demo entry point
========================  ===========================================================

A run is ``Mailbox(FaultyLink(GrpcLink(...)))`` (the fault decorator only with
``--inject-*``; ``FailoverLink([GrpcLink(a), GrpcLink(b)])`` in place of the one link for a
``--server`` list): the control loop talks to the mailbox, the mailbox to the outermost
link, and each link to the next one down; replies come back up through the same objects as
events.

Nothing here imports torch; mujoco only through ``robots.sim`` / ``policies.SimExpertPolicy``;
grpcio / zenoh only through their links; franky / panda-python only in ``robots.panda``
backends, when they are created.
"""
