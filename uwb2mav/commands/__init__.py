"""Implementations of the ``uwb2mav`` subcommands."""
