"""What a run directory's environment.json keeps of the machine."""

import os
import subprocess
import sys
from pathlib import Path

import pytest

from assemblerl import provenance


def test_cpu_id_names_vendor_family_model_stepping(monkeypatch):
    fields = {"vendor_id": "AuthenticAMD", "cpu family": "25", "model": "1", "stepping": "1"}
    monkeypatch.setattr(provenance, "_cpuinfo", fields.get)
    assert provenance.cpu_id() == "AuthenticAMD family 25 model 1 stepping 1"
    del fields["stepping"]
    assert provenance.cpu_id() is None  # not /proc/cpuinfo's layout: nothing made up


@pytest.mark.skipif(not Path("/proc/cpuinfo").exists(), reason="reads /proc/cpuinfo")
def test_record_has_this_machines_cpu_id():
    text = Path("/proc/cpuinfo").read_text(encoding="utf-8").split("\n\n")[0]
    first = dict(
        (k.strip(), v.strip()) for k, _, v in (line.partition(":") for line in text.splitlines())
    )
    record = provenance.environment_record()
    assert record["cpu_id"] == (
        f"{first['vendor_id']} family {first['cpu family']} model {first['model']} "
        f"stepping {first['stepping']}"
    )


def test_machine_line_names_cpu_cores_kernels_commit_and_packages(monkeypatch):
    from importlib import metadata

    import torch

    monkeypatch.setattr(provenance, "source_commit", lambda: "0123456789abcdef" * 2 + "+dirty")
    line = provenance.machine_line()
    assert line.startswith(f"machine: {provenance.cpu_model()}")
    assert f"{os.cpu_count()} cores, {torch.backends.cpu.get_cpu_capability()};" in line
    assert "commit 0123456789ab+dirty;" in line
    assert f"numba {metadata.version('numba')}" in line
    monkeypatch.setattr(provenance, "source_commit", lambda: None)
    assert "commit not a git checkout;" in provenance.machine_line()


def test_the_vector_path_is_pinned_to_avx2_where_the_cpu_has_it_and_nothing_is_set():
    environ = {}
    assert provenance.pin_vector_path(environ, ["avx", "avx2", "avx512f"]) == "avx2"
    assert environ == {"ATEN_CPU_CAPABILITY": "avx2"}
    chosen = {"ATEN_CPU_CAPABILITY": "avx512"}  # the user's choice stays
    assert provenance.pin_vector_path(chosen, ["avx2", "avx512f"]) is None
    assert chosen == {"ATEN_CPU_CAPABILITY": "avx512"}
    for flags in (["sse4_2", "avx"], []):  # no AVX2 (an older x86, another architecture)
        environ = {}
        assert provenance.pin_vector_path(environ, flags) is None and environ == {}


def test_without_cpu_flags_nothing_is_pinned(monkeypatch):
    monkeypatch.setattr(provenance, "cpu_vector_flags", lambda: None)  # not Linux
    environ = {}
    assert provenance.pin_vector_path(environ) is None and environ == {}


def _python(*args: str, **variables: str) -> str:
    """stdout of this Python run with ``args``, in this environment without its
    ``ATEN_CPU_CAPABILITY`` and ``MKL_CBWR`` but with ``variables``."""
    unset = ("ATEN_CPU_CAPABILITY", "MKL_CBWR")
    env = {k: v for k, v in os.environ.items() if k not in unset} | variables
    done = subprocess.run(
        [sys.executable, *args], env=env, capture_output=True, text=True, check=True
    )
    return done.stdout


def test_the_command_pins_the_path_before_pytorch_picks_its_kernels():
    """The assemblerl command (console script and ``python -m assemblerl``) sets the
    variable before its modules load PyTorch (they run PyTorch operations on import, and
    PyTorch reads the variable once); a variable set by the user is left as it is."""
    from importlib import metadata

    (script,) = metadata.entry_points(group="console_scripts", name="assemblerl")
    assert script.value == "assemblerl.__main__:main"
    probe = (
        "import sys; sys.argv = ['assemblerl', 'library', 'list']\n"
        "from assemblerl.__main__ import main\n"
        "try:\n    main()\nexcept SystemExit:\n    pass\n"
        "import os, torch\n"
        "print(os.environ.get('ATEN_CPU_CAPABILITY'), torch.backends.cpu.get_cpu_capability())"
    )
    flags = provenance.cpu_vector_flags() or []
    for preset, expected in ((None, "AVX2"), ("default", "DEFAULT")):
        chosen = {} if preset is None else {"ATEN_CPU_CAPABILITY": preset}
        variable, capability = _python("-c", probe, **chosen).split()[-2:]
        if preset is None and "avx2" not in flags:  # nothing to pin here
            assert variable == "None"
            continue
        assert (variable, capability) == (preset or "avx2", expected)


def _fingerprint_in_a_process(threads: int = 1, **variables: str) -> str:
    probe = (
        f"import torch; torch.set_num_threads({threads})\n"
        "from assemblerl.provenance import float_fingerprint; print(float_fingerprint())"
    )
    return _python("-c", probe, **variables).split()[-1]


def test_the_float_fingerprint_is_the_same_for_the_same_process_and_in_the_record():
    import torch

    state = torch.get_rng_state()
    first = provenance.float_fingerprint()
    assert torch.equal(torch.get_rng_state(), state)  # made mid-run: draws nothing of it
    assert len(first) == 16 and int(first, 16) >= 0
    assert provenance.float_fingerprint() == first
    assert provenance.environment_record()["float_fingerprint"] == first


@pytest.mark.slow
def test_the_float_fingerprint_tells_vector_and_mkl_paths_apart():
    """The same host and packages run on other kernels give the network other floats
    (the main job: solved at step 2304 on this host's default MKL path, at 1792 with
    MKL_CBWR=AVX2, both on AVX2 kernels), and the fingerprint changes with them. On
    another CPU MKL's default path may change the same way with no variable set, which
    only the fingerprint shows."""
    import torch

    avx2 = "avx2" in (provenance.cpu_vector_flags() or [])
    pinned = {"ATEN_CPU_CAPABILITY": "avx2"} if avx2 else {}
    reference = _fingerprint_in_a_process(**pinned)
    assert _fingerprint_in_a_process(**pinned) == reference  # another process, same path
    if avx2:
        assert _fingerprint_in_a_process(ATEN_CPU_CAPABILITY="default") != reference
    if torch.backends.mkl.is_available():
        assert _fingerprint_in_a_process(**pinned, MKL_CBWR="COMPATIBLE") != reference


@pytest.mark.slow
def test_the_environment_command_shows_what_a_training_of_the_command_records():
    """``assemblerl environment`` runs on the command's pinned path with train's threads:
    its fingerprint is the one a ``train`` here writes into environment.json."""
    import json

    record = json.loads(_python("-m", "assemblerl", "environment", "--json"))
    pinned = {"ATEN_CPU_CAPABILITY": "avx2"} if "avx2" in (record["cpu_vector_flags"] or []) else {}
    assert record["variables"].get("ATEN_CPU_CAPABILITY") == pinned.get("ATEN_CPU_CAPABILITY")
    assert record["torch_threads"] == 1  # TrainConfig().torch_threads
    assert record["float_fingerprint"] == _fingerprint_in_a_process(**pinned)
    table = _python("-m", "assemblerl", "environment", "--threads", "2")
    assert "torch 2," in table and _fingerprint_in_a_process(2, **pinned) in table
    # numba's threads as the compiled loops set them in a run (from OMP_NUM_THREADS)
    one = json.loads(_python("-m", "assemblerl", "environment", "--json", OMP_NUM_THREADS="1"))
    assert one["numba_threads"] == 1


def test_source_commit_is_dirty_with_a_new_module_under_src(tmp_path):
    def git(*args):
        subprocess.run(
            ["git", "-C", str(tmp_path), "-c", "user.name=t", "-c", "user.email=t@t", *args],
            check=True,
            capture_output=True,
        )

    (tmp_path / "src").mkdir()
    (tmp_path / "src" / "a.py").write_text("x = 1\n")
    (tmp_path / ".gitignore").write_text("__pycache__/\n")
    git("init", "-q")
    git("add", ".")
    git("commit", "-q", "-m", "one")
    clean = provenance.source_commit(tmp_path)
    assert clean is not None and len(clean) == 40
    (tmp_path / "src" / "__pycache__").mkdir()
    (tmp_path / "src" / "__pycache__" / "a.pyc").write_bytes(b"")  # ignored
    (tmp_path / "notes.txt").write_text("outside src\n")  # not the package
    assert provenance.source_commit(tmp_path) == clean
    (tmp_path / "src" / "b.py").write_text("y = 2\n")  # an untracked module
    assert provenance.source_commit(tmp_path) == clean + "+dirty"
    (tmp_path / "src" / "b.py").unlink()
    (tmp_path / "src" / "a.py").write_text("x = 2\n")  # a changed one
    assert provenance.source_commit(tmp_path) == clean + "+dirty"
    assert provenance.source_commit(tmp_path / "src") is None  # not a checkout's root
