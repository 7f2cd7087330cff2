"""Subcommands of the ``miretr-fast`` CLI, one module each (see :mod:`miretr_fast.cli`)."""
