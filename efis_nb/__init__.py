"""efis_nb: Explicit flows for implicit surfaces (EFIS, SIGGRAPH 2026), as a teaching library.

The public API is small; see README.md for a map of the modules.
"""
from .device import default_device, env_preset
from .flow import EFISFlow, FlowConfig

__version__ = "0.1.0"
__all__ = ["EFISFlow", "FlowConfig", "default_device", "env_preset", "__version__"]
