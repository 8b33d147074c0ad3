"""rtforce: hybrid adaptive impedance force control over CAN.

Importing this package has no side effects: no logging set-up, no bus, no JIT compilation.
"""

__version__ = "0.1.0"
