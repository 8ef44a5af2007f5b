"""Imported first by ``torch_msql/__init__.py``: under a command line, a Ctrl-C while torch
loads is one line and exit status 130, not a traceback (:func:`torch_msql.run.exits.guard_startup`)."""

from .run.exits import guard_startup

guard_startup()
