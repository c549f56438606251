"""The package version, in one place (pyproject.toml), readable by every layer: this module imports nothing
of jaxdelay."""

import importlib.metadata

__version__ = importlib.metadata.version("jaxdelay")
