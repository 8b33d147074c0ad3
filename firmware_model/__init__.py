"""The actuator node: PMDC motor pressing a spring (physics) and its drive firmware."""
