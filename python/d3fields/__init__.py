"""D³Fields engine: fuse multi-view RGB-D, descriptors and masks into a 3D field (numpy in, numpy out)."""

from .errors import (  # noqa: F401
    DeviceError,
    DeviceLostError,
    Error,
    InputError,
    MemoryBudgetError,
    StaleFieldError,
    UnsupportedError,
)
from .d3fields import *  # noqa: F401,F403
from .d3fields import __doc__  # noqa: F401
