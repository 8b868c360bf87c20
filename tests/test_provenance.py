"""What a run directory's environment.json keeps of the machine."""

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
    import os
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
