"""Policies: everything that decides the probe's motion plugs in through :class:`Policy`."""
