"""The simulated rig (hardware in the loop): plant + motor driver + encoders + driver firmware.

A separate process that is the rig, on the other side of the wire from the
controller: ``python -m hil --config hil.toml`` (``rtctl hil``). It imports
only ``plants`` and ``firmware_protocol``; the controller meets it on the wire.

* :mod:`hil.rig` - :class:`~hil.rig.Rig` on a simulated clock (no bus): the
  part the tests drive directly;
* :mod:`hil.server` - the rig paced to wall-clock time on an endpoint;
* :mod:`hil.transport` - python-can bus or pty master;
* :mod:`hil.netns` - `python -m hil.netns`: run a command in a private network namespace (the namespaces are :mod:`firmware_protocol.netns`);
* :mod:`hil.probe` - a minimal host-side client (tests, bench, poking);
* :mod:`hil.bench` - CPU use and real-time factor of the rig process.

See docs/hil.md.
"""
