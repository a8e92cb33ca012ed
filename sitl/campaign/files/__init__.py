"""Shipped campaign files (``saucer-sitl campaign NAME``); format in :mod:`sitl.campaign`."""
