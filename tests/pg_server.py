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

    def _log(self) -> str:
        try:
            with open(os.path.join(self.dir, "log")) as f:
                return f.read()[-4000:]
        except OSError:
            return "(no server log)"

    def start(self) -> str:
        """The URL of a fresh ``optuna`` database; raises with the server's log (and leaves no server and no
        directory behind) when any step fails."""
        started = False
        try:
            self._run(_binary("initdb"), "-D", self.data, "-U", "balarm", "--auth=trust", "-E", "UTF8")
            self._run(_binary("pg_ctl"), "-D", self.data, "-w", "-l", os.path.join(self.dir, "log"), "-o",
                      f"-c listen_addresses=127.0.0.1 -p {self.port} -k {self.dir}", "start")
            last = None
            for _ in range(50):
                try:
                    self._run(_binary("createdb"), "-h", "127.0.0.1", "-p", str(self.port), "-U", "balarm",
                              "optuna")
                    break
                except subprocess.CalledProcessError as e:
                    last = e
                    time.sleep(0.2)
            else:
                raise RuntimeError(f"createdb failed 50 times: {last.stderr.strip()}")
            started = True
            return f"postgresql://balarm@127.0.0.1:{self.port}/optuna"
        except (subprocess.CalledProcessError, subprocess.TimeoutExpired, RuntimeError) as e:
            detail = getattr(e, "stderr", None) or ""
            raise RuntimeError(f"the test PostgreSQL server did not start: {e}\n{detail}\n"
                               f"server log:\n{self._log()}") from e
        finally:
            if not started:
                self.stop(quiet=True)

    def stop(self, quiet: bool = False) -> None:
        """Stop the server (if it runs) and remove its directory; ``quiet``: a failure to stop is not raised."""
        try:
            if os.path.exists(os.path.join(self.data, "postmaster.pid")) or not quiet:
                self._run(_binary("pg_ctl"), "-D", self.data, "-m", "fast", "stop")
        except (subprocess.CalledProcessError, subprocess.TimeoutExpired):
            if not quiet:
                raise
        finally:
            shutil.rmtree(self.dir, ignore_errors=True)
