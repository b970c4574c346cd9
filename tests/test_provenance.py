"""langtable.provenance: which code and which machine made a figure."""

from langtable import provenance

SKYLAKE = """processor\t: 0
model name\t: Intel(R) Xeon(R) Processor @ 2.00GHz
flags\t\t: fpu sse sse2 avx2 fma avx512f avx512bw
processor\t: 1
model name\t: Intel(R) Xeon(R) Processor @ 2.00GHz
flags\t\t: fpu sse sse2 avx2 fma avx512f avx512bw
"""
SAPPHIRE = "model name\t: Intel(R) Xeon(R) Platinum 8481C\nflags\t: avx2 fma avx512f avx512_bf16 amx_bf16 amx_tile\n"
ARM = "processor\t: 0\nFeatures\t: fp asimd\nCPU implementer\t: 0x41\n"


def test_parse_cpuinfo_reads_the_model_and_the_units_that_move_speed():
    assert provenance.parse_cpuinfo(SKYLAKE) == {"cpu": "Intel(R) Xeon(R) Processor @ 2.00GHz",
                                                 "isa": ["avx2", "fma", "avx512f"]}
    amx = provenance.parse_cpuinfo(SAPPHIRE)
    assert amx["cpu"] == "Intel(R) Xeon(R) Platinum 8481C"
    assert amx["isa"] == ["avx2", "fma", "avx512f", "avx512_bf16", "amx_tile", "amx_bf16"]
    assert provenance.parse_cpuinfo(ARM) == {"cpu": None, "isa": []}
    assert provenance.parse_cpuinfo("") == {"cpu": None, "isa": []}


def test_machine_names_cpu_count_python_and_library_versions(tmp_path):
    info = tmp_path / "cpuinfo"
    info.write_text(SAPPHIRE)
    m = provenance.machine(info)
    assert m["cpu"] == "Intel(R) Xeon(R) Platinum 8481C" and "amx_tile" in m["isa"]
    assert m["cpus"] >= 1 and m["python"].count(".") == 2
    assert set(m["packages"]) == set(provenance.PACKAGES)
    assert m["packages"]["numpy"] and m["packages"]["jax"]  # installed with the project
    line = provenance.machine_line(m)
    assert line.startswith("machine: Intel(R) Xeon(R) Platinum 8481C, ") and "amx_tile" in line
    assert f"numpy {m['packages']['numpy']}" in line


def test_machine_without_cpuinfo_still_answers(tmp_path):
    m = provenance.machine(tmp_path / "missing")
    assert m["isa"] == [] and m["cpus"] >= 1
    assert "none of avx2/" in provenance.machine_line(m)
