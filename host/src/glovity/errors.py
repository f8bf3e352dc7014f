"""Exception hierarchy shared by drivers and paths.

Every error a user can meet names the port, the device and the fix; the
subclasses only let callers catch by kind.
"""


class GlovityError(Exception):
    """Base of every error raised on purpose by the glovity package."""


class ConfigError(GlovityError, ValueError):
    """A config file or value is invalid; the message names the field."""


class DeviceError(GlovityError):
    """A device misbehaved (bad reply, fault bit, wrong identity)."""


class DeviceNotFound(DeviceError):
    """No device matched (USB VID:PID scan or an explicit port)."""


class DeviceBusy(DeviceError):
    """The port is held by another process (named in the message and in `holders`)."""

    def __init__(self, message: str, port: str = "", holders: list[tuple[int, str]] | None = None):
        super().__init__(message)
        self.port = port
        self.holders = holders or []


class StaleStream(DeviceError):
    """A stream stopped delivering valid data for longer than its budget."""


class ProtocolVersionError(DeviceError):
    """The device speaks an incompatible protocol major version."""


def require_package(module: str, extra: str, purpose: str):
    """Import an optional SDK or raise an ImportError naming the extra to install."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError as exc:  # pragma: no cover - depends on environment
        raise ImportError(
            f"{purpose} needs the optional package '{module}'. "
            f"Install it with: pip install 'glovity[{extra}]' (or .venv/bin/pip install -e 'host[{extra}]')"
        ) from exc
