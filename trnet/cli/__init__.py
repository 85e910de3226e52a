"""The ``trnet`` command (:mod:`~trnet.cli.commands`), the demo (:mod:`~trnet.cli.demo`) and
``trnet data`` (:mod:`~trnet.cli.data`)."""

from trnet.cli.commands import build_parser, main

__all__ = ["build_parser", "main"]
