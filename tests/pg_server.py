"""Start and stop a throw-away PostgreSQL server on loopback for the tests (the project's own set-up).

Finds ``initdb``/``pg_ctl`` on PATH or under /usr/lib/postgresql/*/bin; as root, runs them as the
``postgres`` user (PostgreSQL refuses to run as root). ``.ci/run`` installs the Debian package first.
"""
from __future__ import annotations

import glob
import os
import pwd
import shutil
import socket
import subprocess
import tempfile
import time


def _binary(name: str) -> str | None:
    found = shutil.which(name)
    if found:
        return found
    cands = sorted(glob.glob(f"/usr/lib/postgresql/*/bin/{name}"))
    return cands[-1] if cands else None


def available() -> bool:
    return all(_binary(n) for n in ("initdb", "pg_ctl", "createdb"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class Server:
    def __init__(self) -> None:
        self.dir = tempfile.mkdtemp(prefix="balarm-pg-")
        self.data = os.path.join(self.dir, "data")
        self.port = _free_port()
        self.prefix: list[str] = []
        if os.geteuid() == 0:
            pwd.getpwnam("postgres")  # KeyError if the package did not create its user
            shutil.chown(self.dir, "postgres")
            self.prefix = ["runuser", "-u", "postgres", "--"]

    def _run(self, *cmd: str) -> None:
        subprocess.run(self.prefix + list(cmd), check=True, capture_output=True, text=True, timeout=120)

    def start(self) -> str:
        self._run(_binary("initdb"), "-D", self.data, "-U", "balarm", "--auth=trust", "-E", "UTF8")
        self._run(_binary("pg_ctl"), "-D", self.data, "-w", "-l", os.path.join(self.dir, "log"), "-o",
                  f"-c listen_addresses=127.0.0.1 -p {self.port} -k {self.dir}", "start")
        for _ in range(50):
            try:
                self._run(_binary("createdb"), "-h", "127.0.0.1", "-p", str(self.port), "-U", "balarm", "optuna")
                break
            except subprocess.CalledProcessError:
                time.sleep(0.2)
        return f"postgresql://balarm@127.0.0.1:{self.port}/optuna"

    def stop(self) -> None:
        try:
            self._run(_binary("pg_ctl"), "-D", self.data, "-m", "fast", "stop")
        finally:
            shutil.rmtree(self.dir, ignore_errors=True)
