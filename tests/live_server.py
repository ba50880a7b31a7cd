"""The tests' live console (``reliability.live``) and a module-scoped fixture of one."""

from __future__ import annotations

import pytest

from reliability.live import ROOT, LiveServer, telemetry, wait_for, wait_terminal

__all__ = ["ROOT", "LiveServer", "module_server", "telemetry", "wait_for", "wait_terminal"]


def module_server(*args: str):
    """A module-scoped ``server`` fixture: one live console started with ``args`` for the module."""

    @pytest.fixture(scope="module")
    def server(tmp_path_factory):
        live = LiveServer(tmp_path_factory.mktemp("console"), *args).start()
        yield live
        live.kill()

    return server
