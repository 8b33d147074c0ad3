"""The actuator node: the drive firmware around the plant physics of ``rtforce.core.physics``, on a bus.

It imports only ``bus`` and ``rtforce.core``, never the controller (tests/test_layers.py).
"""
