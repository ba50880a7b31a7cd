"""A throwaway PostgreSQL server from Debian's binaries, for the persistence tests and the
reliability campaign's ``database-down``.

``make test`` installs the ``postgresql`` package; ``PostgresServer`` runs ``initdb`` and ``pg_ctl``
as the ``postgres`` user (PostgreSQL refuses root) in a temporary folder on a free port, and each
caller gets a fresh database. A machine without the binaries fails the test rather than skip it.
``pause()`` and ``resume()`` stop and start the server on the same data (an outage).
"""

from __future__ import annotations

import os
import shutil
import subprocess
import tempfile
import uuid
from pathlib import Path

from reliability.live import free_port

BIN = sorted(Path("/usr/lib/postgresql").glob("*/bin"))


def _as_postgres(*command: str) -> list[str]:
    return ["runuser", "-u", "postgres", "--", *command] if os.geteuid() == 0 else list(command)


class PostgresServer:
    def __init__(self):
        if not BIN:
            raise RuntimeError("PostgreSQL is not installed (make test installs Debian's postgresql package)")
        self.bin = BIN[-1]
        self.dir = Path(tempfile.mkdtemp(prefix="ultradp-pg-"))
        self.port = free_port()
        if os.geteuid() == 0:
            shutil.chown(self.dir, "postgres", "postgres")
        data = self.dir / "data"
        subprocess.run(
            _as_postgres(str(self.bin / "initdb"), "-D", str(data), "-U", "postgres", "--auth=trust", "-E", "UTF8"),
            check=True,
            capture_output=True,
        )
        self.data = data
        self.resume()

    def resume(self) -> None:
        """Start the server (again) on its data and port; returns once it accepts connections."""
        options = f"-p {self.port} -k {self.dir} -c listen_addresses=127.0.0.1 -c fsync=off"
        subprocess.run(
            _as_postgres(
                str(self.bin / "pg_ctl"),
                "-D",
                str(self.data),
                "-o",
                options,
                "-l",
                str(self.dir / "log"),
                "-w",
                "start",
            ),
            check=True,
            capture_output=True,
        )

    def pause(self) -> None:
        """Stop the server at once (its clients' connections break, new ones are refused)."""
        subprocess.run(
            _as_postgres(str(self.bin / "pg_ctl"), "-D", str(self.data), "-m", "immediate", "-w", "stop"),
            check=True,
            capture_output=True,
        )

    def url(self, database: str = "postgres") -> str:
        return f"postgresql+psycopg://postgres@127.0.0.1:{self.port}/{database}"

    def new_database(self) -> str:
        import psycopg

        name = f"t_{uuid.uuid4().hex[:12]}"
        with psycopg.connect(f"host=127.0.0.1 port={self.port} user=postgres dbname=postgres", autocommit=True) as c:
            c.execute(f"CREATE DATABASE {name}")
        return self.url(name)

    def stop(self) -> None:
        """Stop the server for good and remove its data."""
        subprocess.run(
            _as_postgres(str(self.bin / "pg_ctl"), "-D", str(self.data), "-m", "immediate", "stop"), capture_output=True
        )
        shutil.rmtree(self.dir, ignore_errors=True)
