"""A Jupyter kernel in a sandbox, for running a student's notebook.

On Linux with bubblewrap (Debian's ``bubblewrap``) the kernel gets:

* no network (``--unshare-net``; the kernel talks to the grader over Unix sockets, which
  cross network namespaces where loopback TCP does not);
* a read-only view of the system, a private ``/tmp`` and one writable work folder;
* no view of the paths the grader hides: the solutions, the hidden checks, the gradebook,
  other students' work, and the reference module of the lab being graded;
* its own PID namespace, an unprivileged user when the grader runs as root, and rlimits on
  memory, processes, file size and open files.

Without bubblewrap only the rlimits apply, and :attr:`SandboxedKernel.isolation` says so; the
grader prints that warning in its report.
"""

from __future__ import annotations

import os
import shutil
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from jupyter_client import KernelManager

__all__ = ["CellResult", "Limits", "SandboxedKernel", "bubblewrap_available"]


@dataclass
class Limits:
    """Resource limits for one student kernel.

    Attributes:
        memory_bytes: address-space limit (RLIMIT_AS).
        processes: process limit for the kernel's user (RLIMIT_NPROC), when it runs unprivileged.
        file_bytes: largest file the kernel may write (RLIMIT_FSIZE).
        output_bytes: stdout/stderr kept per cell; the rest is dropped and counted.
        cell_seconds: wall-clock limit of one cell or one check call.
        notebook_seconds: wall-clock limit of one whole notebook.
    """

    memory_bytes: int = 3 * 1024**3
    processes: int = 512
    file_bytes: int = 64 * 1024**2
    output_bytes: int = 64 * 1024
    cell_seconds: float = 300.0
    notebook_seconds: float = 1800.0


@dataclass
class CellResult:
    """What one execution produced."""

    status: str  # "ok", "error", "timeout" or "dead"
    stdout: str = ""
    stderr: str = ""
    error: str = ""
    dropped_bytes: int = 0
    displays: list[dict] = field(default_factory=list)


def folders_to_hidden(path: Path, hidden: list[Path]) -> list[str]:
    """bwrap arguments that recreate, traversable, the folders between a hidden folder and
    ``path`` (which is bound back inside it)."""
    out = []
    for top in hidden:
        if top in path.parents:
            for parent in reversed(path.relative_to(top).parents[:-1]):
                out += ["--perms", "0755", "--dir", str(top / parent)]
    return out


def bubblewrap_available() -> bool:
    """True when ``bwrap`` exists and can start a sandbox here."""
    bwrap = shutil.which("bwrap")
    if not bwrap:
        return False
    import subprocess

    probe = subprocess.run([bwrap, "--ro-bind", "/", "/", "--dev", "/dev", "--unshare-net",
                            "true"], capture_output=True, timeout=30)
    return probe.returncode == 0


class _SandboxKernelManager(KernelManager):
    """A KernelManager whose launch command is the sandboxed one."""

    sandbox_argv: list[str] = []

    def format_kernel_cmd(self, extra_arguments=None):
        # Called once the connection file is written: an unprivileged kernel must read it.
        if os.path.exists(self.connection_file):
            os.chmod(self.connection_file, 0o644)
        return [arg.replace("{connection_file}", self.connection_file) for arg in self.sandbox_argv]


class SandboxedKernel:
    """One student's kernel.

    Args:
        workdir: the only writable folder; the kernel's working directory. It holds the
            kernel's sockets too.
        hide: paths the kernel must not see (folders become empty, files become a module that
            raises ImportError).
        limits: resource limits.
        env: extra environment variables for the kernel.
        sandbox: ``"auto"`` uses bubblewrap when it works, ``"none"`` never does.
    """

    def __init__(self, workdir: Path, hide: list[Path], limits: Limits | None = None,
                 env: dict[str, str] | None = None, sandbox: str = "auto",
                 show: list[Path] | None = None):
        self.workdir = Path(workdir).resolve()
        self.show = [Path(p).resolve() for p in (show or [])]
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.hide = [Path(p).resolve() for p in hide]
        self.limits = limits or Limits()
        self.env = dict(env or {})
        use_bwrap = sandbox == "auto" and bubblewrap_available()
        self.isolation = "bubblewrap" if use_bwrap else "rlimits only (no bubblewrap)"
        self._bwrap = use_bwrap
        self.km: KernelManager | None = None
        self.kc = None

    # -- launch ------------------------------------------------------------------------------

    def _argv(self) -> list[str]:
        python = sys.executable
        limits = self.limits
        prlimit = shutil.which("prlimit")
        inner = [python, "-m", "ipykernel_launcher", "-f", "{connection_file}"]
        if prlimit:
            nproc = [f"--nproc={limits.processes}"] if os.geteuid() == 0 else []
            inner = [prlimit, f"--as={limits.memory_bytes}", f"--fsize={limits.file_bytes}",
                     "--nofile=512", *nproc, "--", *inner]
        if not self._bwrap:
            return inner
        if os.geteuid() == 0 and shutil.which("setpriv"):
            # Drop to an unprivileged uid of its own inside the sandbox: RLIMIT_NPROC then
            # counts only this kernel's processes, so a fork bomb cannot starve its neighbours.
            self._starts = getattr(self, "_starts", 0) + 1
            uid = 60000 + (os.getpid() * 31 + id(self) // 16 + self._starts * 7919) % 5000
            inner = [shutil.which("setpriv"), f"--reuid={uid}", f"--regid={uid}",
                     "--clear-groups", "--inh-caps=-all", *inner]
        argv = [shutil.which("bwrap"), "--ro-bind", "/", "/", "--dev", "/dev", "--proc", "/proc",
                "--perms", "1777", "--tmpfs", "/tmp", "--perms", "1777", "--tmpfs", "/dev/shm",
                "--unshare-net", "--unshare-pid", "--unshare-ipc", "--unshare-uts",
                "--die-with-parent", "--new-session", "--unsetenv", "JPY_PARENT_PID"]
        # The private /tmp (and, as root, /root) hide what lives there: bind back, read-only,
        # what the kernel needs (the interpreter's environment, the installed package's
        # source), making the folders on the way traversable for an unprivileged kernel.
        needed = {Path(sys.prefix).resolve(), Path(sys.base_prefix).resolve()}
        import rlcourse

        needed.add(Path(rlcourse.__file__).resolve().parents[1])
        private = [Path("/tmp")]
        if os.geteuid() == 0:
            argv += ["--perms", "0755", "--tmpfs", "/root"]
            private.append(Path("/root"))
        made: set[Path] = set()

        def folders_to(path: Path) -> list[str]:
            out = []
            for top in private:
                if top in path.parents:
                    for parent in reversed(path.relative_to(top).parents[:-1]):
                        folder = top / parent
                        if folder not in made:
                            out += ["--perms", "0755", "--dir", str(folder)]
                            made.add(folder)
            return out

        for path in sorted(needed):
            if any(top in path.parents for top in private):
                argv += [*folders_to(path), "--ro-bind", str(path), str(path)]
        # Hidden folders become empty; then what must stay visible inside them is bound back
        # (the package source inside a hidden course checkout, the venv); then hidden files
        # inside those become a module that refuses to import.
        for path in self.hide:
            if path.is_dir():
                argv += ["--tmpfs", str(path)]
        for path in self.show:
            if path.exists() and any(h in path.parents for h in self.hide if h.is_dir()):
                argv += [*folders_to_hidden(path, self.hide), "--ro-bind", str(path), str(path)]
        for path in self.hide:
            if path.is_dir() and any(s in path.parents for s in self.show):
                argv += ["--tmpfs", str(path)]
            elif path.is_file():
                argv += ["--ro-bind", str(self._stub()), str(path)]
        argv += [*folders_to(self.workdir),
                 "--bind", str(self.workdir), str(self.workdir), "--chdir", str(self.workdir),
                 "--setenv", "HOME", str(self.workdir), "--setenv", "TMPDIR", "/tmp"]
        return [*argv, "--", *inner]

    def _stub(self) -> Path:
        stub = self.workdir.parent / f".{self.workdir.name}-hidden.py"
        stub.write_text('raise ImportError("this module is hidden while your work is graded")\n')
        return stub

    def start(self) -> None:
        """Start (or restart) the kernel and wait until it answers."""
        self.shutdown()
        connection_file = self.workdir / ".kernel.json"
        km = _SandboxKernelManager(transport="ipc", ip=str(self.workdir / ".kernel-ipc"),
                                   connection_file=str(connection_file))
        km.sandbox_argv = self._argv()
        env = {k: v for k, v in os.environ.items() if k != "JPY_PARENT_PID"}
        env.update(self.env)
        env.setdefault("MUJOCO_GL", "egl")
        if self._bwrap and os.geteuid() == 0:
            os.chmod(self.workdir, 0o777)  # the unprivileged kernel writes here
        self._log = open(self.workdir.parent / "kernel.log", "ab")  # the launcher's own chatter
        km.start_kernel(env=env, cwd=str(self.workdir), stdout=self._log, stderr=self._log)
        kc = km.client()
        kc.start_channels()
        kc.wait_for_ready(timeout=60)
        self.km, self.kc = km, kc

    def shutdown(self) -> None:
        log = getattr(self, "_log", None)
        if log is not None:
            log.close()
            self._log = None
        if self.kc is not None:
            self.kc.stop_channels()
            self.kc = None
        if self.km is not None:
            try:
                self.km.shutdown_kernel(now=True)
            except Exception:  # a kernel that died already
                pass
            self.km = None

    def alive(self) -> bool:
        return self.km is not None and self.km.is_alive()

    # -- execution ---------------------------------------------------------------------------

    def execute(self, code: str, timeout: float | None = None) -> CellResult:
        """Run ``code``; collect (capped) output until the kernel is idle again."""
        if self.kc is None:
            raise RuntimeError("start the kernel first")
        timeout = self.limits.cell_seconds if timeout is None else timeout
        msg_id = self.kc.execute(code, store_history=False, allow_stdin=False)
        result = CellResult(status="ok")
        kept = {"stdout": [], "stderr": []}
        budget = self.limits.output_bytes
        deadline = time.monotonic() + timeout
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                result.status = "timeout"
                break
            try:
                msg = self.kc.get_iopub_msg(timeout=min(remaining, 1.0))
            except Exception:  # queue.Empty: nothing yet
                if not self.alive():
                    result.status = "dead"
                    break
                continue
            if msg.get("parent_header", {}).get("msg_id") != msg_id:
                continue
            kind, content = msg["msg_type"], msg["content"]
            if kind == "stream":
                text = content.get("text", "")
                if budget > 0:
                    kept[content.get("name", "stdout")].append(text[:budget])
                result.dropped_bytes += max(0, len(text) - max(budget, 0))
                budget -= len(text)
            elif kind in ("display_data", "execute_result"):
                result.displays.append(content.get("data", {}))
            elif kind == "error":
                result.status = "error"
                result.error = f"{content.get('ename', '')}: {content.get('evalue', '')}"[:2000]
            elif kind == "status" and content.get("execution_state") == "idle":
                break
        result.stdout = "".join(kept["stdout"])
        result.stderr = "".join(kept["stderr"])
        return result
