"""A node's frame authentication, as ``[bus]`` configures it: plain E2E frames or SecOC (bus.secoc).

Both nodes and the bus observers (the gateway's monitor, the HIL run's watch of the drive) build
their codec and receivers here, so one setting switches the whole wire.
"""

from __future__ import annotations

from collections.abc import Iterable

from bus.codec import FrameCodec, FrameReceiver
from bus.errors import BusError
from rtforce.core.config import Config
from rtforce.core.errors import ConfigError

__all__ = ["authenticated", "node_codec", "node_receiver", "require_authentication"]


def authenticated(config: Config) -> bool:
    """True when ``[bus] authentication = "secoc"``."""
    return config.bus.authentication == "secoc"


def node_codec(config: Config, codec: FrameCodec | None = None) -> FrameCodec:
    """The codec a node sends with: ``codec`` (default: the project's DBC) as it is, or wrapped in a
    :class:`bus.secoc.SecOCCodec` keyed from ``[bus] key_file``. A codec already wrapped is kept.

    Raises :class:`ConfigError` (one line) when the key file is missing, not 0600 or malformed.
    """
    from bus.secoc import SecOCCodec, load_key

    base = codec if codec is not None else FrameCodec()
    if not authenticated(config) or isinstance(base, SecOCCodec):
        return base
    key_file = config.bus.key_file.strip()
    if not key_file:
        raise ConfigError('[bus] key_file: authentication = "secoc" needs a key file (mode 0600)')
    try:
        key = load_key(key_file)
    except BusError as err:
        raise ConfigError(f"[bus] key_file: {err}") from None
    try:
        return SecOCCodec(base, key)  # type: ignore[return-value]
    except BusError as err:  # a DBC without the SecOC attributes
        raise ConfigError(f"[bus] authentication: {err}") from None


def node_receiver(config: Config, listen_to: Iterable[str], codec: FrameCodec) -> FrameReceiver:
    """The receiver matching ``codec`` (from :func:`node_codec`): SecOC-checked when it authenticates."""
    from bus.secoc import receiver_for

    return receiver_for(listen_to, codec, freshness_window_s=config.bus.freshness_window)  # type: ignore[return-value]


def require_authentication(config: Config) -> None:
    """Under ``[gateway] require_authentication``: ConfigError unless ``[bus]`` authenticates."""
    if config.gateway.require_authentication and not authenticated(config):
        raise ConfigError(
            '[gateway] require_authentication: refusing to start: [bus] authentication is "none", not "secoc"'
        )
