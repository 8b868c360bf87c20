"""Where a result was computed: package versions, the CPU and its vector path, threads.

Training is reproducible for a given seed *on one machine and software stack*: two runs
of the same config give the same ``metrics.csv`` (wall-clock aside). Across machines
they need not: PyTorch picks its kernels by the CPU's vector instructions
(``torch.backends.cpu.get_cpu_capability()``: AVX-512, AVX2 or none) and MKL picks its
code path by CPU, so the policy's floating-point results, and after enough PPO updates
its choices, can differ while every reward stays bitwise the same (the geometry does
not depend on them). The README's main job is such a case. :func:`environment_record`
is what a run directory keeps of this (``environment.json``), so two runs that differ
can be told apart, and its :func:`float_fingerprint` shows whether two stacks gave some
of the network's operations the same floats. ``ATEN_CPU_CAPABILITY`` (e.g. ``default`` or
``avx2``, set before PyTorch's first operation) pins PyTorch's path, ``MKL_CBWR`` MKL's
(a fixed branch on Intel CPUs only: on others MKL's documentation says it takes its
``AUTO`` branch). The ``assemblerl`` command pins PyTorch's to AVX2 where the CPU has it
(:func:`pin_vector_path`) and leaves MKL's to MKL.
"""

from __future__ import annotations

import os
import platform
import subprocess
import sys
import time
from collections.abc import MutableMapping, Sequence
from importlib import metadata
from pathlib import Path
from typing import Any

PACKAGES = (
    "assemblerl",
    "torch",
    "numpy",
    "scipy",
    "gymnasium",
    "stable-baselines3",
    "sb3-contrib",
    "torch-geometric",
    "numba",
    "pykdtree",
    "trimesh",
)
"""Distributions whose versions a record lists (the ones results depend on)."""

ENV_VARIABLES = (
    "ATEN_CPU_CAPABILITY",
    "MKL_CBWR",
    "OMP_NUM_THREADS",
    "MKL_NUM_THREADS",
    "NUMBA_NUM_THREADS",
    "ASSEMBLERL_LIBRARY",
)
"""Environment variables that change results or their speed, recorded when set."""


def _version(name: str) -> str | None:
    try:
        return metadata.version(name)
    except metadata.PackageNotFoundError:
        return None


VECTOR_FLAGS = ("sse4_2", "avx", "avx2", "fma", "avx512f", "avx512_bf16", "avx512_vnni", "amx_tile")
"""CPU flags that decide which kernels PyTorch, MKL and numba pick (Linux names)."""


def _cpuinfo(field: str) -> str | None:
    try:
        for line in Path("/proc/cpuinfo").read_text(encoding="utf-8").splitlines():
            if line.split(":", 1)[0].strip() == field:
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return None


def cpu_model() -> str:
    """The CPU's model name (``/proc/cpuinfo`` on Linux, else ``platform.processor()``)."""
    return _cpuinfo("model name") or platform.processor() or platform.machine()


def cpu_id() -> str | None:
    """Vendor, family, model and stepping (``/proc/cpuinfo``; None elsewhere): the model
    name of a virtual machine's CPU is often only "AMD EPYC", which names no generation,
    and MKL picks its kernels by the generation."""
    fields = [_cpuinfo(f) for f in ("vendor_id", "cpu family", "model", "stepping")]
    if any(f is None for f in fields):
        return None
    vendor, family, model, stepping = fields
    return f"{vendor} family {family} model {model} stepping {stepping}"


def cpu_vector_flags() -> list[str] | None:
    """Which of :data:`VECTOR_FLAGS` the CPU has (None where ``/proc/cpuinfo`` is not)."""
    flags = _cpuinfo("flags")
    return None if flags is None else [f for f in VECTOR_FLAGS if f in flags.split()]


PINNED_VECTOR_PATH = "avx2"
"""PyTorch's kernels that the ``assemblerl`` command runs on an x86 CPU with AVX2."""


def pin_vector_path(
    environ: MutableMapping[str, str] | None = None, flags: Sequence[str] | None = None
) -> str | None:
    """Set ``ATEN_CPU_CAPABILITY`` to :data:`PINNED_VECTOR_PATH` when the CPU has AVX2
    and the variable is not set, so that a run on an AVX-512 machine is the run of an
    AVX2 one: PyTorch would take its AVX-512 kernels there, whose floats differ in the
    last bits, and after enough PPO updates so do the policy's choices (the README's
    main job and its Lack table moved so between two hosts; pinned, they gave the same
    steps on both). It costs nothing measurable here. The ``assemblerl`` command calls it
    first: PyTorch reads the variable once, at its first operation, and the processes it
    starts (grid and env workers) inherit it. Returns the value set, or None when
    nothing was: the variable is set already (the user's choice, e.g. ``avx512`` for
    PyTorch's own pick or ``default``), or the CPU has no AVX2 or no ``/proc/cpuinfo``
    (other machines keep PyTorch's choice)."""
    environ = os.environ if environ is None else environ
    if "ATEN_CPU_CAPABILITY" in environ:
        return None
    flags = cpu_vector_flags() if flags is None else flags
    if not flags or "avx2" not in flags:
        return None
    environ["ATEN_CPU_CAPABILITY"] = PINNED_VECTOR_PATH
    return PINNED_VECTOR_PATH


def source_commit(root: Path | None = None) -> str | None:
    """The git commit of the package's source tree (``+dirty`` with uncommitted changes
    under ``src/``, a new file not ignored by ``.gitignore`` included: a module added
    for an experiment changes what ran), or None when it is not a git checkout (an
    installed wheel). ``root``: the checkout (default: this package's)."""
    root = Path(__file__).resolve().parents[2] if root is None else Path(root)
    if not (root / ".git").exists():
        return None

    def git(*args: str) -> subprocess.CompletedProcess[str]:
        command = ["git", "-C", str(root), *args]
        return subprocess.run(command, capture_output=True, text=True, timeout=10, check=False)

    try:
        head = git("rev-parse", "HEAD")
        if head.returncode != 0:
            return None
        dirty = git("status", "--porcelain", "--untracked-files=normal", "--", "src")
        return head.stdout.strip() + ("+dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        return None


def _probe_values(*shape: int):
    """Floats in [-1, 1) from integer hashing alone, so that the probe's inputs are the
    same bits on every machine (no random generator, no vector path involved)."""
    import torch

    count = 1
    for n in shape:
        count *= n
    index = torch.arange(count, dtype=torch.int64)
    mixed = (index * 2654435761 + 12345) % (1 << 24)  # Knuth's multiplicative hash
    return (mixed.to(torch.float32) / float(1 << 23) - 1.0).reshape(shape)  # exact


def float_fingerprint() -> str:
    """16 hex digits of a hash of operations the policy's training runs, on fixed inputs,
    in this process (its vector path, MKL's code path, its thread count): two processes
    with different fingerprints ran these operations, the policy's initialisation among
    them, on different floats, whatever the other fields of the record say; equal
    fingerprints say only that the probed operations agree. What they cover, each seen
    to change with
    the setting named (this machine, 2026-12-24): softmax and log-softmax (PyTorch's
    AVX2, AVX-512 and no-vector kernels all differ), a seeded orthogonal initialisation
    (SB3's policy init: a QR factorisation by MKL's LAPACK, which differs with
    ``MKL_CBWR`` and with the number of threads, and a normal draw, which differs
    without vector kernels), matrix products (MKL's GEMM) and two Adam steps. A few
    milliseconds (a process's first Adam step costs about a second more where nothing
    has imported what it needs, as SB3 has in a training); made with the record, after
    the run has set its threads."""
    import hashlib

    import torch

    h = hashlib.sha256()
    x, w, b = _probe_values(84, 256), _probe_values(256, 64) / 16, _probe_values(64)
    with torch.no_grad():
        y = torch.addmm(b, x, w)
        batch = torch.bmm(_probe_values(4, 84, 84).gt(0.5).float(), x.expand(4, 84, 256))
        init = torch.nn.init.orthogonal_(
            torch.empty(64, 256), generator=torch.Generator().manual_seed(0)
        )
        outputs = [y, batch, torch.softmax(y, -1), torch.log_softmax(y, -1), torch.tanh(y), init]
    # plain tensors, not an nn.Linear, whose init would draw from the global generator
    # (the record is made in the middle of a run; its draws must stay the run's)
    weight, bias = w.T.clone().requires_grad_(), b.clone().requires_grad_()
    optimiser = torch.optim.Adam([weight, bias], lr=1e-3)
    for _ in range(2):
        optimiser.zero_grad()
        torch.tanh(torch.nn.functional.linear(x, weight, bias)).square().mean().backward()
        optimiser.step()
    outputs += [weight.detach(), bias.detach()]
    for output in outputs:
        h.update(output.contiguous().numpy().tobytes())
    return h.hexdigest()[:16]


def environment_record() -> dict[str, Any]:
    """A JSON-ready description of this process's machine and software stack."""
    import torch  # imported here: the record is also made where torch is loaded anyway

    try:
        import numba

        # the compiled loops set numba's threads from OMP_NUM_THREADS when imported: the
        # record counts them as a process that runs the loops has them (assemblerl
        # environment imports nothing else that would)
        import assemblerl.geometry.compiled  # noqa: F401

        numba_threads: int | None = numba.get_num_threads()
    except ImportError:  # pragma: no cover - numba is a dependency
        numba_threads = None
    return {
        "time_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "source_commit": source_commit(),
        "python": sys.version.split()[0],
        "platform": platform.platform(),
        "cpu": cpu_model(),
        "cpu_id": cpu_id(),
        "cpu_vector_flags": cpu_vector_flags(),
        "cpu_count": os.cpu_count(),
        "torch_cpu_capability": torch.backends.cpu.get_cpu_capability(),
        "torch_threads": torch.get_num_threads(),
        "float_fingerprint": float_fingerprint(),
        "numba_threads": numba_threads,
        "packages": {name: _version(name) for name in PACKAGES},
        "variables": {k: os.environ[k] for k in ENV_VARIABLES if k in os.environ},
    }


def short_commit(commit: object) -> str:
    """A :func:`source_commit` as shown in tables: 12 hex digits (``+dirty`` kept), or
    "not a git checkout" for none."""
    if not commit:
        return "not a git checkout"
    text = str(commit)
    return text[:12] + ("+dirty" if text.endswith("+dirty") else "")


def cpu_label(model: object, ident: object) -> str:
    """A CPU as shown in tables: its model name and, where known, ``[`` its
    :func:`cpu_id` ``]``."""
    return f"{model}" + (f" [{ident}]" if ident else "")


def machine_line() -> str:
    """One line for the head of a timing benchmark's output: where it ran, so that two
    runs' seconds can be told apart (the CPU, its PyTorch kernels, the source commit and
    the packages the timed code runs on)."""
    import torch

    cpu = cpu_label(cpu_model(), cpu_id())
    packages = ", ".join(f"{n} {_version(n)}" for n in ("torch", "numpy", "numba", "pykdtree"))
    return (
        f"machine: {cpu}, {os.cpu_count()} cores, {torch.backends.cpu.get_cpu_capability()}; "
        f"commit {short_commit(source_commit())}; {packages}"
    )
