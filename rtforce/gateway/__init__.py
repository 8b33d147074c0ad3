"""``rtforce gateway``: the controller as a service on a real CAN bus (docs/deployment.md).

Modules: :mod:`~rtforce.gateway.service` (the service: checks, bus log, status file),
:mod:`~rtforce.gateway.lifecycle` (its states and transitions), :mod:`~rtforce.gateway.checks`
(bus present, up, bit rate), :mod:`~rtforce.gateway.buslog` (rotating bus log),
:mod:`~rtforce.gateway.monitor` (what the bus says), :mod:`~rtforce.gateway.status` (atomic JSON),
:mod:`~rtforce.gateway.windows` (the supervisor's scored windows).
The controller process is :mod:`rtforce.controller_process`'s, as for ``rtforce hil``.
Importing this package loads none of them.
"""
