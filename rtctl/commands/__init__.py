"""The commands of ``rtctl``, one module each: ``register(subparsers)`` adds the command's
parser (its arguments and help) and ``run(args) -> int`` does it. ``common`` holds what they
share. ``rtctl.cli`` registers them in order and runs the one asked for.

At import, a command module takes the standard library and ``common`` only: whatever its work
needs (numpy, Numba, the configuration, ``plants``) is imported inside ``run`` (``plants`` and
the like for help texts inside ``register``), so ``rtctl --help``, ``rtctl ctl`` and the
daemon's start-up stay cheap.
"""
