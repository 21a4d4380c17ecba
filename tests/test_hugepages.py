"""fmdepth_jax.runtime.hugepages: parsing, and that the re-executed process really gets huge pages from glibc."""

import os
import signal
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

from fmdepth_jax.runtime import hugepages

ROOT = Path(__file__).resolve().parents[1]


def test_glibc_versions():
    assert hugepages.glibc_at_least("glibc 2.35")
    assert hugepages.glibc_at_least("glibc 2.40")
    assert hugepages.glibc_at_least("glibc 3.0")
    assert not hugepages.glibc_at_least("glibc 2.34")
    assert not hugepages.glibc_at_least("")
    assert not hugepages.glibc_at_least("musl 1.2")


def test_thp_modes():
    assert hugepages.thp_mode("always [madvise] never\n") == "madvise"
    assert hugepages.thp_mode("[always] madvise never") == "always"
    assert hugepages.thp_mode("always madvise [never]") == "never"
    assert hugepages.thp_mode("") is None


# Maps 64 MB with malloc ten times (glibc serves that with mmap), touches every byte, frees it,
# and prints the minor page faults; the script re-executes itself first, as train.py does.
_PROBE = textwrap.dedent("""
    import ctypes, os, resource
    from fmdepth_jax.runtime import hugepages
    pid = os.getpid()
    hugepages.reexec_with_huge_pages()
    libc = ctypes.CDLL("libc.so.6")
    libc.malloc.restype = ctypes.c_void_p
    libc.free.argtypes = [ctypes.c_void_p]
    size = 64 << 20
    before = resource.getrusage(resource.RUSAGE_SELF).ru_minflt
    for _ in range(10):
        block = libc.malloc(size)
        ctypes.memset(block, 1, size)
        libc.free(block)
    faults = resource.getrusage(resource.RUSAGE_SELF).ru_minflt - before
    print(pid, os.getpid(), hugepages.active(), faults)
""")


def _probe(tmp_path, **env):
    script = tmp_path / "probe.py"
    script.write_text(_PROBE)
    environ = {
        k: v
        for k, v in os.environ.items()
        if k not in ("GLIBC_TUNABLES", hugepages.ENV_SWITCH, hugepages._ENV_DONE)
    }
    environ.update(env, PYTHONPATH=str(ROOT))
    out = subprocess.run(
        [sys.executable, str(script)],
        env=environ,
        capture_output=True,
        text=True,
        check=True,
        timeout=120,
    ).stdout.split()
    return int(out[0]), int(out[1]), out[2] == "True", int(out[3])


@pytest.mark.skipif(
    hugepages.unavailable_reason() is not None,
    reason=f"huge pages unavailable: {hugepages.unavailable_reason()}",
)
def test_reexec_gives_huge_pages_and_the_switch_turns_it_off(tmp_path):
    pid_before, pid_after, on, faults_on = _probe(tmp_path)
    assert on and pid_before == pid_after  # execv: the same process, restarted
    _, _, off, faults_off = _probe(tmp_path, **{hugepages.ENV_SWITCH: "0"})
    assert not off
    # 640 MB touched: ~164k faults of 4 KB pages; with 2 MB pages a few hundred (where the
    # kernel has huge pages to give; it falls back to small pages when memory is fragmented)
    assert faults_off > 100_000
    assert faults_on < faults_off / 4


def test_no_reexec_for_stdin_scripts():
    environ = {
        k: v for k, v in os.environ.items() if k not in ("GLIBC_TUNABLES", hugepages._ENV_DONE)
    }
    environ["PYTHONPATH"] = str(ROOT)
    code = "from fmdepth_jax.runtime import hugepages; hugepages.reexec_with_huge_pages(); print('ran once')"
    out = subprocess.run(
        [sys.executable, "-"],
        input=code,
        env=environ,
        capture_output=True,
        text=True,
        check=True,
        timeout=60,
    ).stdout
    assert out.strip() == "ran once"


def test_a_stop_signal_during_the_re_exec_reaches_the_new_process():
    """A Ctrl-C that lands while the script restarts itself is held across the exec and ends the new
    process as the entry points report one (not lost: the run must not go on and exit with 0)."""
    root = str(ROOT)
    code = f"""
import os, signal, sys
sys.path.insert(0, {root!r})
from fmdepth_jax.runtime import hugepages
if os.environ.get("FMDEPTH_HUGE_PAGES_REEXECUTED"):
    hugepages.reexec_with_huge_pages()  # the new process: delivers what was held
    print("went on")
    sys.exit(0)
os.environ["FMDEPTH_HUGE_PAGES_REEXECUTED"] = "1"
signal.pthread_sigmask(signal.SIG_BLOCK, hugepages._STOP_SIGNALS)  # as reexec_with_huge_pages does
os.kill(os.getpid(), signal.SIGINT)  # arrives between the block and the exec
os.execv(sys.executable, [sys.executable, "-c", sys.argv[1], sys.argv[1]])
"""
    # as from a shell: pytest-xdist's workers ignore SIGINT, and an ignored signal stays ignored
    proc = subprocess.run(
        [sys.executable, "-c", code, code],
        capture_output=True,
        text=True,
        timeout=60,
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )
    assert (proc.returncode, proc.stdout, proc.stderr) == (130, "", "error: interrupted (Ctrl-C)\n")
