"""The exceptions the engine raises, one class per kind of failure (the Rust error's `kind()`).

Every engine error is a :class:`Error`; catch a subclass to act on one kind:

- :class:`InputError` (also a ``ValueError``): the caller's input — arguments, arrays, files,
  parameters, options that do not go together. Mend the input and call again.
- :class:`UnsupportedError`: a request this backend or adapter cannot serve (the message says
  what would, e.g. another backend or fewer descriptor channels).
- :class:`DeviceLostError` (also a ``RuntimeError``): the GPU device was lost; this engine cannot
  be used any more, a new ``Engine`` opens a new device.
- :class:`MemoryBudgetError` (also a ``MemoryError``): over the engine's device memory budget or
  the field's output limit; nothing of the call was kept and the engine goes on.
- :class:`DeviceError` (also a ``RuntimeError``): the device or engine failed otherwise (no
  adapter, a rejected shader, a failed device operation, an engine left unusable).

And one of the bindings' own state: :class:`StaleFieldError` (also a ``RuntimeError``), a
``Field`` used after a later ``Engine.fuse`` on its engine replaced its frame.
"""


class Error(Exception):
    """Base of every error the d3fields engine raises."""


class InputError(Error, ValueError):
    """Bad input: arguments, arrays, files or parameters."""


class UnsupportedError(Error):
    """A request this backend or adapter cannot serve."""


class DeviceLostError(Error, RuntimeError):
    """The GPU device was lost; make a new Engine."""


class MemoryBudgetError(Error, MemoryError):
    """Over a memory budget; the engine goes on."""


class DeviceError(Error, RuntimeError):
    """The device or the engine failed otherwise."""


class StaleFieldError(Error, RuntimeError):
    """A Field used after a later Engine.fuse on its engine replaced its frame; fuse again."""


__all__ = [
    "Error", "InputError", "UnsupportedError", "DeviceLostError", "MemoryBudgetError", "DeviceError", "StaleFieldError",
]
