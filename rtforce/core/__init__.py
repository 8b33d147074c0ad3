"""The core both nodes stand on: configuration, errors, the real-time runtime, plant physics, the
drive's arithmetic and numba's set-up. It imports only the ``bus`` package, never the controller,
the plant emulator (``firmware_model``) or what composes them (simulate, hil, cli ...).

Importing it has no side effects (no scheduling change, no JIT compilation, no matplotlib).
"""
