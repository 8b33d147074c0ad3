"""The wire: DBC frame definitions, E2E codec (counter + CRC) and the python-can transport factory."""
