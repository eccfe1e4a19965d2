"""The log's API under its former module name; import it from :mod:`morl_control.log` instead."""
from morl_control.log import *  # noqa: F403
from morl_control.log import __all__  # noqa: F401
