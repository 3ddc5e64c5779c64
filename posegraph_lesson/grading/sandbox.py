"""The confinement of a student's kernel: resource limits, Landlock, and a guard that reaps escapees.

Every kernel is started by :func:`start_guarded` (from the grader's fork server, or as
``python -m posegraph_lesson.grading.sandbox`` without one). The process that calls it becomes the
kernel's **guard**: a child subreaper that forks the kernel, waits for it, and once it is gone kills
every process left below it (a ``setsid`` or double-fork escapee is re-parented to the guard, not to
init, so it cannot outlive the kernel). The kernel itself, before any student code runs:

1. starts its own session and process group (the grader kills the group on a timeout);
2. sets ``RLIMIT_AS`` (memory), ``RLIMIT_CPU`` and ``RLIMIT_FSIZE`` (256 MiB per file);
3. where the Linux kernel offers Landlock (5.13 or newer, unprivileged), restricts itself and all its
   future children to a file-system ruleset: **read and execute** only the interpreter's prefixes,
   the site-packages and the course package, ``/usr``, ``/lib*``, ``/bin``, ``/etc``, ``/dev/null``,
   ``/dev/urandom``, ``/sys/devices/system/cpu`` and ``/proc/self``; **read and write** only its own
   throw-away folder (which also holds its temp dir). The submissions, the grader's output folder, the
   private copies of the other submissions and the user's home are out of reach: opening them fails
   with ``PermissionError``. With Landlock ABI 4 or newer TCP bind and connect are denied too (the
   kernel talks to the grader over Unix sockets); with ABI 6 or newer it cannot signal processes
   outside its sandbox (the grader, the guard, other kernels) nor reach abstract Unix sockets.

What this does not protect: the kernel still runs as the grading user, so without Landlock (macOS,
Windows, Linux before 5.13, or a container that blocks the system calls) it can read and write what
that user can (the grader says so once, and ``--require-sandbox`` refuses to grade); reading the
allowed system paths is possible (they hold no course secrets; the package's own source is public);
UDP and other non-TCP networking stays open; and CPU time is bounded per process, not per kernel.
"""

from __future__ import annotations

import contextlib
import ctypes
import functools
import json
import os
import platform
import resource
import select
import signal
import site
import stat
import subprocess
import sys
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from pathlib import Path

# Landlock's system calls (the same numbers on x86-64 and arm64) and flags, from <linux/landlock.h>.
_SYS_CREATE_RULESET, _SYS_ADD_RULE, _SYS_RESTRICT_SELF = 444, 445, 446
_CREATE_RULESET_VERSION = 1
_RULE_PATH_BENEATH = 1
_PR_SET_NO_NEW_PRIVS = 38
_PR_SET_CHILD_SUBREAPER = 36
_PR_SET_PDEATHSIG = 1

_FS_EXECUTE, _FS_WRITE_FILE, _FS_READ_FILE, _FS_READ_DIR = 1 << 0, 1 << 1, 1 << 2, 1 << 3
_FS_TRUNCATE, _FS_IOCTL_DEV = 1 << 14, 1 << 15
#: The file-system rights each ABI version knows (each adds to the one before).
_FS_BY_ABI = {1: (1 << 13) - 1, 2: (1 << 14) - 1, 3: (1 << 15) - 1, 5: (1 << 16) - 1}
_FILE_RIGHTS = _FS_EXECUTE | _FS_WRITE_FILE | _FS_READ_FILE | _FS_TRUNCATE | _FS_IOCTL_DEV
_READ = _FS_EXECUTE | _FS_READ_FILE | _FS_READ_DIR
_NET_BIND_TCP, _NET_CONNECT_TCP = 1, 2
_SCOPE_ABSTRACT_UNIX_SOCKET, _SCOPE_SIGNAL = 1, 2
#: The entries of ``/proc/self`` a kernel may read: not ``net/`` (the sockets of every process in its
#: network namespace) nor ``task/`` (which holds ``net/`` again).
PROC_SELF = ("fd", "fdinfo", "status", "stat", "statm", "maps", "smaps", "limits", "cgroup", "mountinfo", "mounts",
             "cmdline", "comm", "exe", "auxv", "io", "environ", "oom_score_adj", "personality")
_CLONE_NEWUSER, _CLONE_NEWNET = 0x10000000, 0x40000000
#: Largest file a kernel may write (``RLIMIT_FSIZE``; Python then gets ``OSError: File too large``).
MAX_FILE_BYTES = 256 * 2**20


class _RulesetAttr(ctypes.Structure):
    _fields_ = [("handled_access_fs", ctypes.c_uint64), ("handled_access_net", ctypes.c_uint64),
                ("scoped", ctypes.c_uint64)]


class _PathBeneathAttr(ctypes.Structure):
    _pack_ = 1
    _fields_ = [("allowed_access", ctypes.c_uint64), ("parent_fd", ctypes.c_int32)]


def _libc() -> ctypes.CDLL:
    libc = ctypes.CDLL(None, use_errno=True)
    libc.syscall.restype = ctypes.c_long
    return libc


def _query_abi() -> int:
    """The Landlock ABI version the kernel reports (0: none; Landlock needs Linux 5.13 or newer)."""
    if platform.system() != "Linux":
        return 0
    try:
        abi = _libc().syscall(_SYS_CREATE_RULESET, None, ctypes.c_size_t(0), ctypes.c_uint32(_CREATE_RULESET_VERSION))
    except (OSError, AttributeError):
        return 0
    return max(0, int(abi))


# Restricts a throw-away interpreter to reading "/": a container's seccomp filter may report an ABI
# but refuse the restriction itself.
_PROBE = (
    "import runpy, sys\n"
    "sandbox = runpy.run_path(sys.argv[1], run_name='landlock_probe')\n"  # this file alone, not the package
    "sys.exit(0 if sandbox['apply_landlock'](['/'], []) > 0 else 1)\n"
)


@functools.cache
def landlock_abi() -> int:
    """The Landlock ABI version a kernel will be confined with here (0: none), probed once per process."""
    if _query_abi() <= 0:
        return 0
    try:
        res = subprocess.run([sys.executable, "-I", "-c", _PROBE, __file__], capture_output=True, timeout=60)
    except (OSError, subprocess.TimeoutExpired):
        return 0
    return _query_abi() if res.returncode == 0 else 0


def sandbox_status() -> str:
    """One sentence on the confinement this machine gives a kernel (for the grader's output and feedback)."""
    abi = landlock_abi()
    if abi <= 0:
        return ("no Landlock on this system (it needs Linux 5.13 or newer): kernels run with memory, CPU and time "
                "limits only, and can read and write whatever the grading user can")
    net = ", no TCP" if abi >= 4 else ""
    scope = ", no signals to other processes" if abi >= 6 else ""
    ns = ", its own network namespace" if network_isolation() else \
        " (no network namespace here: kernels share one list of Unix sockets)"
    return (f"Landlock ABI {abi}: each kernel reads only the system and Python paths and writes only its own "
            f"folder{net}{scope}{ns}")


@dataclass(frozen=True)
class Policy:
    """What one kernel may touch (paths as strings, so the policy travels as JSON to the fork server)."""

    read: tuple[str, ...]
    write: tuple[str, ...]
    memory_bytes: int = 0
    cpu_seconds: int = 0

    def to_json(self) -> dict:
        return {"read": list(self.read), "write": list(self.write), "mem": self.memory_bytes, "cpu": self.cpu_seconds}

    @classmethod
    def from_json(cls, d: dict) -> Policy:
        return cls(tuple(d["read"]), tuple(d["write"]), int(d["mem"]), int(d["cpu"]))


def readable_paths() -> tuple[str, ...]:
    """What Python, the installed packages and the system need to read (existing paths only)."""
    here = Path(__file__).resolve().parents[1]  # the course package (an editable install lives in the checkout)
    candidates = [sys.prefix, sys.base_prefix, sys.exec_prefix, sys.base_exec_prefix,
                  str(Path(sys.executable).resolve().parent), *site.getsitepackages(), str(here),
                  "/usr", "/lib", "/lib32", "/lib64", "/bin", "/sbin", "/etc", "/opt/conda",
                  "/dev/null", "/dev/urandom", "/dev/random", "/sys/devices/system/cpu",
                  *(f"/proc/self/{entry}" for entry in PROC_SELF)]
    user_site = site.getusersitepackages() if site.ENABLE_USER_SITE else ""
    if user_site and any(p.startswith(user_site) for p in sys.path):
        candidates.append(user_site)
    out: list[str] = []
    for c in candidates:
        if c and os.path.exists(c) and c not in out:
            out.append(c)
    return tuple(out)


def _add_rule(libc: ctypes.CDLL, ruleset: int, path: str, access: int) -> None:
    try:
        fd = os.open(path, os.O_PATH | os.O_CLOEXEC)
    except OSError:
        return  # a path that vanished grants nothing
    try:
        if not os.path.isdir(path):
            access &= _FILE_RIGHTS
        attr = _PathBeneathAttr(access, fd)
        if libc.syscall(_SYS_ADD_RULE, ctypes.c_int(ruleset), ctypes.c_int(_RULE_PATH_BENEATH),
                        ctypes.byref(attr), ctypes.c_uint32(0)) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"landlock_add_rule({path}): {os.strerror(err)}")
    finally:
        os.close(fd)


def apply_landlock(read: Sequence[str], write: Sequence[str]) -> int:
    """Restrict this process (and its future children) to ``read`` and ``write``; the ABI used (0: none).

    Must be called while the process has one thread (Landlock restricts the calling thread and the
    threads and processes it creates afterwards).
    """
    abi = _query_abi()
    if abi <= 0:
        return 0
    handled = _FS_BY_ABI[max(k for k in _FS_BY_ABI if k <= abi)]
    attr = _RulesetAttr(handled, _NET_BIND_TCP | _NET_CONNECT_TCP if abi >= 4 else 0,
                        _SCOPE_ABSTRACT_UNIX_SOCKET | _SCOPE_SIGNAL if abi >= 6 else 0)
    size = 24 if abi >= 6 else 16 if abi >= 4 else 8
    libc = _libc()
    ruleset = libc.syscall(_SYS_CREATE_RULESET, ctypes.byref(attr), ctypes.c_size_t(size), ctypes.c_uint32(0))
    if ruleset < 0:
        err = ctypes.get_errno()
        raise OSError(err, f"landlock_create_ruleset: {os.strerror(err)}")
    try:
        for path in read:
            _add_rule(libc, ruleset, path, _READ & handled)
        for path in write:
            _add_rule(libc, ruleset, path, handled)
        if libc.prctl(_PR_SET_NO_NEW_PRIVS, 1, 0, 0, 0) != 0:
            raise OSError(ctypes.get_errno(), "prctl(PR_SET_NO_NEW_PRIVS)")
        if libc.syscall(_SYS_RESTRICT_SELF, ctypes.c_int(ruleset), ctypes.c_uint32(0)) != 0:
            err = ctypes.get_errno()
            raise OSError(err, f"landlock_restrict_self: {os.strerror(err)}")
    finally:
        os.close(ruleset)
    return abi


def _write(path: str, text: str) -> None:
    fd = os.open(path, os.O_WRONLY)
    try:
        os.write(fd, text.encode())
    finally:
        os.close(fd)


def isolate_network(libc: ctypes.CDLL | None = None) -> bool:
    """Move this process into a network namespace of its own (in a user namespace of its own when needed).

    Then ``/proc/self/net/unix`` lists only its own sockets and abstract Unix sockets of other processes
    are out of reach; named Unix sockets stay reachable by path (the grader's channel). Needs one thread.
    True when it worked (unprivileged user namespaces allowed, or the right to create network namespaces).
    """
    if platform.system() != "Linux":
        return False
    libc = libc or _libc()
    uid, gid = os.geteuid(), os.getegid()
    if libc.unshare(_CLONE_NEWUSER | _CLONE_NEWNET) == 0:
        try:  # keep our own ids inside (else we would appear as 65534)
            _write("/proc/self/setgroups", "deny")
            _write("/proc/self/uid_map", f"{uid} {uid} 1")
            _write("/proc/self/gid_map", f"{gid} {gid} 1")
        except OSError:
            pass
        return True
    return libc.unshare(_CLONE_NEWNET) == 0


def _probe_isolation() -> bool:
    libc = _libc()  # loaded here: the child of a threaded process must not load libraries
    r, w = os.pipe()
    pid = os.fork()
    if pid == 0:
        try:
            os.write(w, b"1" if isolate_network(libc) else b"0")
        finally:
            os._exit(0)
    os.close(w)
    try:
        ready, _, _ = select.select([r], [], [], 10.0)
        ok = bool(ready) and os.read(r, 1) == b"1"
    finally:
        os.close(r)
        if not ok:
            with contextlib.suppress(ProcessLookupError):
                os.kill(pid, signal.SIGKILL)
        os.waitpid(pid, 0)
    return ok


@functools.cache
def network_isolation() -> bool:
    """Whether kernels here get a network namespace of their own (probed once per process, in a fork)."""
    if platform.system() != "Linux" or not hasattr(os, "fork"):
        return False
    try:
        return _probe_isolation()
    except OSError:
        return False


def confine(policy: Policy) -> int:
    """In the kernel process, before any student code: network namespace, new session, limits, Landlock.

    Returns the Landlock ABI applied (0: none).
    """
    isolate_network()
    os.setsid()
    if policy.memory_bytes > 0:
        resource.setrlimit(resource.RLIMIT_AS, (policy.memory_bytes, policy.memory_bytes))
    if policy.cpu_seconds > 0:
        resource.setrlimit(resource.RLIMIT_CPU, (policy.cpu_seconds, policy.cpu_seconds + 5))
    resource.setrlimit(resource.RLIMIT_FSIZE, (MAX_FILE_BYTES, MAX_FILE_BYTES))
    return apply_landlock(policy.read, policy.write)


def _children() -> list[int]:
    pid = os.getpid()
    try:
        text = Path(f"/proc/{pid}/task/{pid}/children").read_text()
    except OSError:
        return []
    return [int(p) for p in text.split()]


def _reap_all() -> None:
    """Kill and reap every process left below this one (escapees are re-parented here)."""
    while True:
        for pid in _children():
            try:
                os.kill(pid, signal.SIGKILL)
            except ProcessLookupError:
                pass
        try:
            os.waitpid(-1, 0)
        except ChildProcessError:
            return


def start_guarded(run_kernel: Callable[[], None], report_pid: Callable[[int], None]) -> None:
    """Become the guard of one kernel: fork it, report its pid, wait, reap what it left; never returns.

    ``run_kernel`` runs in the child (it confines itself and becomes the kernel); ``report_pid`` runs
    here with the kernel's pid. If the guard's parent (the grader, or its fork server) dies first, say
    with a Dask worker that is killed, the guard kills the kernel and everything below it and exits:
    no kernel outlives the grading run that started it.
    """
    signal.signal(signal.SIGCHLD, signal.SIG_DFL)
    kernel = [0]  # the kernel's pid once forked

    def orphaned(_signum: int, _frame: object) -> None:
        if kernel[0] > 0:
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.killpg(kernel[0], signal.SIGKILL)
            with contextlib.suppress(ProcessLookupError, PermissionError):
                os.kill(kernel[0], signal.SIGKILL)  # before its setsid the kernel is not a group leader yet
        _reap_all()
        os._exit(0)

    parent = os.getppid()
    signal.signal(signal.SIGTERM, orphaned)
    try:
        libc = _libc()
        libc.prctl(_PR_SET_CHILD_SUBREAPER, 1, 0, 0, 0)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM, 0, 0, 0)  # the parent's death, as a SIGTERM here
    except (OSError, AttributeError):
        pass  # not Linux: escapees are not reaped, and a dead grader's kernels are not killed
    if os.getppid() != parent:  # the parent died before the death signal was armed
        os._exit(0)
    signal.pthread_sigmask(signal.SIG_BLOCK, {signal.SIGTERM})  # no death signal between fork and kernel[0]
    pid = os.fork()
    if pid == 0:
        try:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)
            signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
            run_kernel()
        finally:
            os._exit(1)
    kernel[0] = pid
    signal.pthread_sigmask(signal.SIG_UNBLOCK, {signal.SIGTERM})
    try:
        report_pid(pid)
        while True:
            try:
                done, _ = os.waitpid(pid, 0)
            except ChildProcessError:
                break
            if done == pid:
                break
        signal.signal(signal.SIGTERM, signal.SIG_IGN)  # the kernel is gone: reap the rest undisturbed
        _reap_all()
    finally:
        os._exit(0)


def write_new(path: str | os.PathLike, data: bytes) -> None:
    """Create ``path`` (a name no file or link may hold yet) and write ``data``, never following a link.

    For every file the grader writes into a kernel's folder: the kernel may have planted a symlink there.
    """
    fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC, 0o600)
    with os.fdopen(fd, "wb") as f:
        f.write(data)


def read_regular(path: str | os.PathLike, limit: int) -> bytes | None:
    """The bytes of the regular file ``path`` if it has at most ``limit`` of them; None otherwise.

    Links, FIFOs and devices the kernel may have put in its folder are refused without blocking.
    """
    try:
        fd = os.open(path, os.O_RDONLY | os.O_NOFOLLOW | os.O_NONBLOCK | os.O_CLOEXEC)
    except OSError:
        return None
    with os.fdopen(fd, "rb") as f:
        st = os.fstat(f.fileno())
        if not stat.S_ISREG(st.st_mode) or st.st_size > limit:
            return None
        data = f.read(limit + 1)
    return data if len(data) <= limit else None


def redirect_output(log: str) -> None:
    """Standard input from ``/dev/null``, standard output and error to the new file ``log``."""
    fd = os.open(log, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    os.close(null)


def _launch_exec(policy: Policy, log: str, argv: list[str]) -> None:
    redirect_output(log)
    confine(policy)
    os.execv(sys.executable, [sys.executable, *argv])


def main(argv: Sequence[str] | None = None) -> None:
    """``python -m posegraph_lesson.grading.sandbox POLICY_JSON LOG -- KERNEL ARGS``: a guarded kernel.

    Prints the kernel's pid on a line of its own, then guards it (used when no fork server runs).
    """
    args = list(sys.argv[1:] if argv is None else argv)
    policy, log = Policy.from_json(json.loads(args[0])), args[1]
    kernel_argv = args[args.index("--") + 1:]

    def report(pid: int) -> None:
        sys.stdout.write(f"{pid}\n")
        sys.stdout.flush()
        os.close(1)

    start_guarded(lambda: _launch_exec(policy, log, kernel_argv), report)


if __name__ == "__main__":
    main()
