"""A Jupyter kernel in a sandbox, for running a student's notebook.

On Linux with bubblewrap (Debian's ``bubblewrap``) the kernel gets:

* no network (``--unshare-net``; the kernel talks to the grader over Unix sockets, which
  cross network namespaces where loopback TCP does not);
* an empty environment but for a few fixed variables (none of the grader's);
* a read-only view of the system, a private size-limited ``/tmp`` (its working folder and
  home) and ``/dev/shm``; the host folder that holds its sockets is writable only while it
  starts (as root; otherwise it stays writable, each file under the file-size limit);
* no view of the paths the grader hides: the solutions, the hidden checks, the gradebook,
  other students' work, the checks, and the reference modules of the graded and later labs;
* its own PID namespace, an unprivileged user when the grader runs as root, and rlimits on
  memory, processes, file size and open files.

Without bubblewrap only the rlimits apply, and :attr:`SandboxedKernel.isolation` says so; the
grader prints that warning in its report.

The grader never reads the kernel's messages itself. A small **kernel host** process
(``python -m rlcourse.grading.sandbox``) holds the Jupyter client: it reads each message's
size before it parses it, keeps only what the grader asked for (a capped stream, the bridge's
answers up to :attr:`Limits.reply_bytes`), counts and drops the rest, and runs under its own
memory limit. Whatever a submission floods the kernel's sockets with, the most it can do is
kill that host, which costs the cell it was running, like a dead kernel.
"""

from __future__ import annotations

import json
import os
import select
import shutil
import signal
import struct
import subprocess
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

__all__ = ["CellResult", "Limits", "SandboxedKernel", "bubblewrap_available", "kernel_env"]


@dataclass
class Limits:
    """Resource limits for one student kernel.

    Attributes:
        memory_bytes: address-space limit (RLIMIT_AS) of the kernel.
        processes: process limit for the kernel's user (RLIMIT_NPROC), when it runs unprivileged.
        file_bytes: largest file the kernel may write (RLIMIT_FSIZE).
        tmp_bytes: size of the kernel's private ``/tmp`` (its working folder), and of its
            ``/dev/shm``, each.
        output_bytes: stdout/stderr kept per cell; the rest is dropped and counted.
        reply_bytes: the largest message from the kernel the grader parses, so the largest
            answer of one bridge call; larger messages are dropped unread and counted.
        host_memory_bytes: address-space limit of the kernel host, the process that reads
            the kernel's messages for the grader.
        cell_seconds: wall-clock limit of one cell or one check call.
        notebook_seconds: wall-clock limit of one whole notebook, enforced during a cell too.
    """

    memory_bytes: int = 3 * 1024**3
    processes: int = 512
    file_bytes: int = 64 * 1024**2
    tmp_bytes: int = 512 * 1024**2
    output_bytes: int = 64 * 1024
    reply_bytes: int = 8 * 1024**2
    host_memory_bytes: int = 1024**3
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
    refused: list[int] = field(default_factory=list)  # sizes of answers dropped as too large


def folders_to_hidden(path: Path, hidden: list[Path]) -> list[str]:
    """Bwrap arguments that recreate, traversable, the folders between a hidden folder and
    ``path`` (which is bound back inside it)."""
    out = []
    for top in hidden:
        if top in path.parents:
            for parent in reversed(path.relative_to(top).parents[:-1]):
                out += ["--perms", "0755", "--dir", str(top / parent)]
    return out


# The variables a kernel may inherit from the grader: numerical-library settings that this
# machine may need to compute correctly (older OpenBLAS builds on some processors), and
# rendering. Nothing else of the grader's environment reaches student code.
_INHERITED = ("OPENBLAS_CORETYPE", "OPENBLAS_L2_SIZE", "MUJOCO_GL", "PYOPENGL_PLATFORM")


def kernel_env(extra: dict[str, str] | None = None, home: str = "/tmp/work") -> dict[str, str]:
    """The whole environment of a student's kernel: fixed values, a few inherited ones, and
    ``extra`` (the fast-mode switch, thread counts).

    ``PYTHONPATH`` is the source of the ``rlcourse`` the grader runs, which the sandbox shows:
    the kernel imports the same package, wherever the venv's own install points (a checkout
    under /tmp, which the kernel's private /tmp hides, or a different copy of the course).
    """
    import rlcourse

    env = {"PATH": f"{Path(sys.executable).parent}:/usr/local/bin:/usr/bin:/bin",
           "HOME": home, "TMPDIR": "/tmp", "LANG": "C.UTF-8", "PYTHONNOUSERSITE": "1",
           "MPLCONFIGDIR": f"{home}/.matplotlib", "MUJOCO_GL": "egl",
           "PYTHONPATH": str(Path(rlcourse.__file__).resolve().parents[1])}
    env.update({k: os.environ[k] for k in _INHERITED if k in os.environ})
    env.update(extra or {})
    return env


# --------------------------------------------------------------------------------------------
# Inside the kernel host
# --------------------------------------------------------------------------------------------

_HEADER_BYTES = 64 * 1024  # a message's header or parent header larger than this is dropped


class _HostedKernel:
    """The kernel and its Jupyter client, as the kernel host runs them."""

    def __init__(self, config: dict):
        self.workdir = Path(config["workdir"])
        self.hide = [Path(p) for p in config["hide"]]
        self.show = [Path(p) for p in config["show"]]
        self.replace = {Path(k): Path(v) for k, v in config["replace"].items()}
        self.limits = Limits(**config["limits"])
        self.env = dict(config["env"])
        self._bwrap = bool(config["bwrap"])
        self._starts = int(config.get("starts", 0))
        self.km = None
        self.kc = None
        self._log = None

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
            self._starts += 1
            uid = 60000 + (os.getpid() * 31 + self._starts * 7919) % 5000
            inner = [shutil.which("setpriv"), f"--reuid={uid}", f"--regid={uid}",
                     "--clear-groups", "--inh-caps=-all", *inner]
        argv = [shutil.which("bwrap"), "--ro-bind", "/", "/", "--dev", "/dev", "--proc", "/proc",
                "--perms", "1777", "--size", str(limits.tmp_bytes), "--tmpfs", "/tmp",
                "--perms", "1777", "--size", str(limits.tmp_bytes), "--tmpfs", "/dev/shm",
                "--unshare-net", "--unshare-pid", "--unshare-ipc", "--unshare-uts",
                "--die-with-parent", "--new-session", "--clearenv"]
        for key, value in self.env.items():
            argv += ["--setenv", key, value]
        # The private /tmp (and, as root, /root) hide what lives there: bind back, read-only,
        # what the kernel needs (the interpreter's environment, the installed package's
        # source), making the folders on the way traversable for an unprivileged kernel.
        needed = {Path(sys.prefix).resolve(), Path(sys.base_prefix).resolve(), *self.show}
        private = [Path("/tmp")]
        if os.geteuid() == 0:
            argv += ["--perms", "0755", "--size", "65536", "--tmpfs", "/root"]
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
        # Hidden folders become empty and read-only (shallowest first, so a hidden folder
        # inside another is hidden too); then what must stay visible inside them is bound back
        # (the package source inside a hidden course checkout, the venv); then what is hidden
        # inside those is hidden again, and stand-in files are bound over hidden modules.
        hidden_dirs = sorted((p for p in self.hide if p.is_dir()), key=lambda p: len(p.parts))
        mounted = []
        for path in hidden_dirs:
            if not any(h in path.parents for h in hidden_dirs):
                argv += ["--size", "65536", "--tmpfs", str(path)]
                mounted.append(path)
        for path in self.show:
            if path.exists() and any(h in path.parents for h in hidden_dirs):
                argv += [*folders_to_hidden(path, hidden_dirs), "--ro-bind", str(path), str(path)]
        for path in hidden_dirs:
            if any(s in path.parents for s in self.show) and path not in mounted:
                argv += ["--size", "65536", "--tmpfs", str(path)]
                mounted.append(path)
        stub = self._stub()
        for path in self.hide:
            if path.is_file() and path not in self.replace:
                argv += ["--ro-bind", str(stub), str(path)]
        for path, source in self.replace.items():
            argv += ["--ro-bind", str(source), str(path)]
        for path in mounted:
            argv += ["--remount-ro", str(path)]
        home = self.env.get("HOME", "/tmp/work")
        argv += [*folders_to(self.workdir),
                 "--bind", str(self.workdir), str(self.workdir),
                 "--perms", "0777", "--dir", home, "--chdir", home]
        return [*argv, "--", *inner]

    def _stub(self) -> Path:
        stub = self.workdir.parent / f".{self.workdir.name}-hidden.py"
        stub.write_text('raise ImportError("this module is hidden while your work is graded")\n')
        return stub

    def start(self) -> None:
        from jupyter_client import KernelManager

        class SandboxKernelManager(KernelManager):
            def format_kernel_cmd(inner_self, extra_arguments=None):  # noqa: N805
                # Called once the connection file is written: an unprivileged kernel reads it.
                if os.path.exists(inner_self.connection_file):
                    os.chmod(inner_self.connection_file, 0o644)
                return [a.replace("{connection_file}", inner_self.connection_file)
                        for a in argv]

        self.shutdown()
        argv = self._argv()
        km = SandboxKernelManager(transport="ipc", ip=str(self.workdir / ".kernel-ipc"),
                                  connection_file=str(self.workdir / ".kernel.json"))
        env = self.env if self._bwrap else {**self.env, "HOME": str(self.workdir),
                                            "MPLCONFIGDIR": str(self.workdir / ".matplotlib")}
        if self._bwrap and os.geteuid() == 0:
            os.chmod(self.workdir, 0o777)  # the unprivileged kernel writes its sockets here
        self._log = open(self.workdir.parent / "kernel.log", "ab")  # the launcher's chatter
        km.start_kernel(env=dict(env), cwd=str(self.workdir), stdout=self._log,
                        stderr=self._log)
        kc = km.client()
        kc.start_channels(hb=False)
        kc.wait_for_ready(timeout=60)
        if self._bwrap and os.geteuid() == 0:
            # Its sockets are bound: from now on the kernel, under a uid of its own, can write
            # nothing on the grader's disk (student code runs only after this point).
            os.chmod(self.workdir, 0o755)
        self.km, self.kc = km, kc

    def shutdown(self) -> None:
        """Stop the kernel and close its channels and log."""
        if self._log is not None:
            self._log.close()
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
        """Whether the kernel is running."""
        return self.km is not None and self.km.is_alive()

    def execute(self, code: str, timeout: float, keep: str | None) -> CellResult:
        """Run ``code``; collect capped output until the kernel is idle again.

        Each message's size is read before it is parsed: one over ``reply_bytes`` is dropped
        unread (and, if it was an answer of the kind ``keep``, noted in ``refused``). Display
        data is never kept, except the ``keep`` entry of an answer.
        """
        import zmq

        if self.kc is None:
            raise RuntimeError("start the kernel first")
        msg_id = self.kc.execute(code, store_history=False, allow_stdin=False)
        iopub = self.kc.iopub_channel.socket
        others = [self.kc.shell_channel.socket, self.kc.stdin_channel.socket,
                  self.kc.control_channel.socket]
        poller = zmq.Poller()
        for sock in (iopub, *others):
            poller.register(sock, zmq.POLLIN)
        result = CellResult(status="ok")
        kept = {"stdout": [], "stderr": []}
        budget = self.limits.output_bytes
        deadline = time.monotonic() + timeout
        last_check = time.monotonic()
        while True:
            remaining = deadline - time.monotonic()
            if remaining <= 0:
                result.status = "timeout"
                break
            ready = dict(poller.poll(int(min(remaining, 1.0) * 1000)))
            for sock in others:  # replies the grader does not read: drained unparsed
                while sock in ready and sock.poll(0):
                    sock.recv_multipart(copy=False)
            if iopub not in ready:
                if time.monotonic() - last_check > 1.0:
                    last_check = time.monotonic()
                    if not self.alive():
                        result.status = "dead"
                        break
                continue
            frames = iopub.recv_multipart(copy=False)
            size = sum(len(f) for f in frames)
            parts = _split(frames)
            if parts is None:
                result.dropped_bytes += size
                continue
            header, parent, content_frame = parts
            if parent.get("msg_id") != msg_id:
                continue
            kind = header.get("msg_type")
            if size > self.limits.reply_bytes:
                result.dropped_bytes += size
                if keep and kind in ("display_data", "execute_result"):
                    result.refused.append(size)
                continue
            try:
                content = json.loads(content_frame.bytes)
            except ValueError:
                result.dropped_bytes += size
                continue
            if not isinstance(content, dict):
                continue
            if kind == "stream":
                text = str(content.get("text", ""))
                name = "stderr" if content.get("name") == "stderr" else "stdout"
                if budget > 0:
                    kept[name].append(text[:budget])
                result.dropped_bytes += max(0, len(text) - max(budget, 0))
                budget -= len(text)
            elif kind in ("display_data", "execute_result"):
                data = content.get("data")
                if keep and isinstance(data, dict) and keep in data:
                    result.displays.append({keep: data[keep]})
                else:
                    result.dropped_bytes += size
            elif kind == "error":
                result.status = "error"
                result.error = (f"{str(content.get('ename', ''))[:200]}: "
                                f"{str(content.get('evalue', ''))[:1800]}")
            elif kind == "status" and content.get("execution_state") == "idle":
                break
        result.stdout = "".join(kept["stdout"])
        result.stderr = "".join(kept["stderr"])
        return result


def _split(frames: list) -> tuple[dict, dict, object] | None:
    """A raw Jupyter message's header and parent header (parsed) and its content frame."""
    delim = next((i for i, f in enumerate(frames) if len(f) == 9 and f.bytes == b"<IDS|MSG>"),
                 None)
    if delim is None:
        return None
    msg = frames[delim + 1:]
    if len(msg) < 5 or len(msg[1]) > _HEADER_BYTES or len(msg[2]) > _HEADER_BYTES:
        return None
    try:
        header, parent = json.loads(msg[1].bytes), json.loads(msg[2].bytes)
    except ValueError:
        return None
    if not isinstance(header, dict) or not isinstance(parent, dict):
        return None
    return header, parent, msg[4]


def _read_frame(stream) -> dict | None:
    head = stream.read(8)
    if len(head) < 8:
        return None
    (n,) = struct.unpack("<Q", head)
    return json.loads(stream.read(n))


def _write_frame(stream, obj: dict) -> None:
    data = json.dumps(obj).encode()
    stream.write(struct.pack("<Q", len(data)) + data)
    stream.flush()


def _host_main() -> None:
    """The kernel host: commands on stdin, answers on stdout, one JSON frame each."""
    import resource

    stdin, stdout = sys.stdin.buffer, sys.stdout.buffer
    sys.stdout = sys.stderr  # nothing else may write to the answer pipe
    config = _read_frame(stdin)
    limit = int(config["limits"]["host_memory_bytes"])
    if shutil.which("prlimit"):  # the kernel raises its own limit again through prlimit
        _, hard = resource.getrlimit(resource.RLIMIT_AS)
        resource.setrlimit(resource.RLIMIT_AS, (limit, hard))
    kernel = _HostedKernel(config)
    while True:
        command = _read_frame(stdin)
        if command is None or command["op"] == "exit":
            kernel.shutdown()
            return
        try:
            if command["op"] == "start":
                kernel.start()
                process = getattr(kernel.km.provisioner, "process", None)
                answer = {"ok": True, "pid": getattr(process, "pid", None)}
            elif command["op"] == "execute":
                answer = {"ok": True, "result": asdict(kernel.execute(
                    command["code"], float(command["timeout"]), command.get("keep")))}
            elif command["op"] == "alive":
                answer = {"ok": True, "alive": kernel.alive()}
            elif command["op"] == "shutdown":
                kernel.shutdown()
                answer = {"ok": True}
            else:
                answer = {"ok": False, "error": f"unknown op {command['op']!r}"}
        except MemoryError:
            raise
        except Exception as exc:
            answer = {"ok": False, "error": f"{type(exc).__name__}: {exc}"}
        _write_frame(stdout, answer)


# --------------------------------------------------------------------------------------------
# In the grader
# --------------------------------------------------------------------------------------------


def bubblewrap_available() -> bool:
    """True when ``bwrap`` exists and can start a sandbox here."""
    bwrap = shutil.which("bwrap")
    if not bwrap:
        return False
    probe = subprocess.run([bwrap, "--ro-bind", "/", "/", "--dev", "/dev", "--unshare-net",
                            "true"], capture_output=True, timeout=30)
    return probe.returncode == 0


class SandboxedKernel:
    """One student's kernel, run and read by a kernel host process.

    Args:
        workdir: the host folder that holds the kernel's sockets and connection file; the only
            host folder the kernel may write. Its working folder is a private ``/tmp/work``.
        hide: paths the kernel must not see (folders become empty, files become a module that
            raises ImportError).
        limits: resource limits.
        env: extra environment variables for the kernel (on top of :func:`kernel_env`).
        sandbox: ``"auto"`` uses bubblewrap when it works, ``"none"`` never does.
        show: paths inside hidden folders that the kernel must still see (read-only).
        replace: ``{path: file}``: files bound, read-only, over paths inside hidden folders.
    """

    # Seconds the host may take beyond a cell's own limit before it is killed.
    GRACE = 30.0

    def __init__(self, workdir: Path, hide: list[Path], limits: Limits | None = None,
                 env: dict[str, str] | None = None, sandbox: str = "auto",
                 show: list[Path] | None = None, replace: dict[Path, Path] | None = None):
        self.workdir = Path(workdir).resolve()
        self.workdir.mkdir(parents=True, exist_ok=True)
        self.show = [Path(p).resolve() for p in (show or [])]
        self.hide = [Path(p).resolve() for p in hide]
        self.replace = {Path(k): Path(v).resolve() for k, v in (replace or {}).items()}
        self.limits = limits or Limits()
        self.env = kernel_env(env)
        use_bwrap = sandbox == "auto" and bubblewrap_available()
        self.isolation = "bubblewrap" if use_bwrap else "rlimits only (no bubblewrap)"
        self._bwrap = use_bwrap
        self._host: subprocess.Popen | None = None
        self._started = False
        self._starts = 0

    # -- the host process ------------------------------------------------------------------

    def _spawn(self) -> None:
        self._kill_host()
        env = {**os.environ, "MALLOC_ARENA_MAX": "2"}
        import rlcourse

        env["PYTHONPATH"] = str(Path(rlcourse.__file__).resolve().parents[1])
        self._host = subprocess.Popen(
            [sys.executable, "-m", "rlcourse.grading.sandbox"], stdin=subprocess.PIPE,
            stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=env, start_new_session=True)
        self._starts += 7
        _write_frame(self._host.stdin, {
            "workdir": str(self.workdir), "hide": [str(p) for p in self.hide],
            "show": [str(p) for p in self.show],
            "replace": {str(k): str(v) for k, v in self.replace.items()},
            "limits": asdict(self.limits), "env": self.env, "bwrap": self._bwrap,
            "starts": self._starts})

    def _kill_host(self) -> None:
        """Kill the host, and the kernel it started: the kernel runs in a session of its own,
        so it would outlive its host without bubblewrap's --die-with-parent."""
        host, self._host = self._host, None
        kernel, self._kernel_pid = getattr(self, "_kernel_pid", None), None
        self._started = False
        for group in (kernel, host.pid if host is not None else None):
            if group:
                try:
                    os.killpg(group, signal.SIGKILL)
                except (ProcessLookupError, PermissionError):
                    pass
        if host is not None:
            host.wait(timeout=30)

    def _ask(self, command: dict, timeout: float) -> dict | None:
        """Send a command; the host's answer, or None if it died or overran ``timeout``."""
        if self._host is None:
            return None
        try:
            _write_frame(self._host.stdin, command)
        except (BrokenPipeError, OSError):
            self._kill_host()
            return None
        out = self._host.stdout
        ready, _, _ = select.select([out], [], [], timeout)
        if not ready:
            self._kill_host()
            return None
        try:
            answer = _read_frame(out)
        except (OSError, ValueError):
            answer = None
        if answer is None:
            self._kill_host()
        return answer

    # -- the kernel ------------------------------------------------------------------------

    def start(self) -> None:
        """Start (or restart) the kernel and wait until it answers."""
        self._spawn()
        answer = self._ask({"op": "start"}, 90 + self.GRACE)
        if answer is None or not answer.get("ok"):
            why = answer.get("error") if answer else "the kernel host did not answer"
            self._kill_host()
            raise RuntimeError(f"the kernel did not start: {why}")
        self._kernel_pid = answer.get("pid") if isinstance(answer.get("pid"), int) else None
        self._started = True

    def shutdown(self) -> None:
        """Ask the host to stop the kernel, and kill both if they linger."""
        if self._host is not None and self._host.poll() is None:
            try:
                _write_frame(self._host.stdin, {"op": "exit"})
                self._host.wait(timeout=20)
            except (OSError, subprocess.TimeoutExpired):
                pass
        self._kill_host()

    def alive(self) -> bool:
        """Whether the kernel is running, as its host sees it."""
        if not self._started:
            return False
        answer = self._ask({"op": "alive"}, 30)
        return bool(answer and answer.get("alive"))

    def execute(self, code: str, timeout: float | None = None,
                keep: str | None = None) -> CellResult:
        """Run ``code`` in the kernel; capped output until it is idle again.

        Args:
            code: the cell.
            timeout: seconds (default: the cell limit).
            keep: a MIME type whose display data the caller wants back (the bridge's answers);
                all other display data is counted and dropped.
        """
        if not self._started:
            raise RuntimeError("start the kernel first")
        timeout = self.limits.cell_seconds if timeout is None else max(0.0, timeout)
        answer = self._ask({"op": "execute", "code": code, "timeout": timeout, "keep": keep},
                           timeout + self.GRACE)
        if answer is None:
            return CellResult(status="dead", error=(
                "the grader stopped reading the kernel: its output overwhelmed the reader's "
                f"{self.limits.host_memory_bytes // 2**20} MB, or it stopped answering"))
        if not answer.get("ok"):
            return CellResult(status="dead", error=str(answer.get("error", ""))[:2000])
        return CellResult(**answer["result"])


if __name__ == "__main__":
    _host_main()
