"""D³Fields engine: fuse multi-view RGB-D, descriptors and masks into a 3D field (numpy in, numpy out)."""

from .errors import DeviceError, DeviceLostError, Error, InputError, MemoryBudgetError, UnsupportedError  # noqa: F401
from .d3fields import *  # noqa: F401,F403
from .d3fields import __doc__  # noqa: F401
